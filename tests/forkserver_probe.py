"""What a forkserver's worker has imported: a task function in a module that imports nothing."""

import sys


def loaded(name: str) -> bool:
    return name in sys.modules
