"""drivelog: drive logs to a balanced, route-annotated dataset and a CIL driving policy."""

from drivelog.dataset import Dataset, open_dataset
from drivelog.errors import CanError, DrivelogError, LogError, ProfileError
from drivelog.logs import LogMessage, TopicInfo, open_log

__version__ = "0.1.0"

__all__ = [
    "CanError",
    "Dataset",
    "DrivelogError",
    "LogError",
    "LogMessage",
    "ProfileError",
    "TopicInfo",
    "__version__",
    "open_dataset",
    "open_log",
]
