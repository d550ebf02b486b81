"""The exceptions drivelog raises for bad input; anything else is a bug."""


class DrivelogError(Exception):
    """Root of every error a user can cause: the message says what and where."""


class LogError(DrivelogError):
    """A log file or folder cannot be read."""


class ProfileError(DrivelogError):
    """A vehicle profile is invalid or does not fit the log."""


class CanError(DrivelogError):
    """A DBC file cannot be loaded or a CAN signal cannot be decoded."""
