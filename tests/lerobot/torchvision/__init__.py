"""A stand-in for the three pieces of torchvision that LeRobot's dataset code imports.

The registry's torchvision wheels are CUDA builds that do not load against the CPU torch of
this project, and `lerobot-dataset` leaves torchvision out of its requirements. Loading a
dataset imports exactly these:

- `torchvision.transforms.ToTensor` (ledataset/datasets/utils.py, for image features; drivelog
  exports videos, so it is never called here);
- `torchvision.set_video_backend` and `torchvision.io.VideoReader(path, "video")` with `seek`
  and iteration yielding {"data": (C, H, W) uint8, "pts": seconds}, which LeRobot's "pyav"
  video backend uses (ledataset/datasets/video_utils.py). They are written here on PyAV, as
  torchvision's own pyav backend is.
"""

from __future__ import annotations

from . import io, transforms

_backend = "pyav"


def set_video_backend(backend: str) -> None:
    global _backend
    if backend != "pyav":
        raise ValueError(f"this stand-in has only the pyav video backend, not {backend}")
    _backend = backend


def get_video_backend() -> str:
    return _backend


__all__ = ["get_video_backend", "io", "set_video_backend", "transforms"]
