"""The `drivelog` command line: argument parsing, progress display, errors to exit codes."""
