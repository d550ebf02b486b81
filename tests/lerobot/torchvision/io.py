"""`VideoReader` on PyAV, as torchvision's pyav backend has it: seek, then frames in order."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import av
import torch


class VideoReader:
    def __init__(self, path: str, stream: str = "video") -> None:
        if stream != "video":
            raise ValueError("this stand-in reads the video stream only")
        self.container = av.open(path)
        self._stream = self.container.streams.video[0]
        self._start = 0.0

    def seek(self, seconds: float, keyframes_only: bool = False) -> VideoReader:
        # Seek to the key frame at or before `seconds`; frames before `seconds` still come
        # (torchvision's reader decodes from the key frame too; LeRobot picks the nearest).
        base = self._stream.time_base
        self.container.seek(
            int(seconds / base), stream=self._stream, backward=True, any_frame=False
        )
        self._start = seconds
        return self

    def __iter__(self) -> Iterator[dict[str, Any]]:
        for frame in self.container.decode(self._stream):
            pts = float(frame.pts * self._stream.time_base)
            data = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1)
            yield {"data": data, "pts": pts}
