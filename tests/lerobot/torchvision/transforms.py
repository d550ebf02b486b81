"""`ToTensor`, the one transform LeRobot's dataset loading names (for image features)."""

from __future__ import annotations

import numpy as np
import torch


class ToTensor:
    def __call__(self, picture: object) -> torch.Tensor:
        array = np.asarray(picture)
        if array.ndim == 2:
            array = array[:, :, None]
        return torch.from_numpy(array.transpose(2, 0, 1).copy()).float().div(255)
