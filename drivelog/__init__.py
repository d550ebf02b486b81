"""drivelog: drive logs to a balanced, route-annotated dataset and a CIL driving policy."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from drivelog.errors import CanError, DrivelogError, LogError, ProfileError

if TYPE_CHECKING:
    from drivelog.dataset import Dataset, open_dataset
    from drivelog.logs import LogMessage, TopicInfo, open_log

__version__ = "0.1.0"

# The public names that need numpy, pandas or the log libraries load on first use, so that
# `import drivelog` (and every `drivelog.x` submodule, the CLI's among them) starts at once.
_LAZY = {
    "Dataset": "drivelog.dataset",
    "open_dataset": "drivelog.dataset",
    "LogMessage": "drivelog.logs",
    "TopicInfo": "drivelog.logs",
    "open_log": "drivelog.logs",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'drivelog' has no attribute '{name}'")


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
