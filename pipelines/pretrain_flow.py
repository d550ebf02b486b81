"""`drivelog pretrain DATASET... --flow --out FLOW`: MVF's optical-flow model, learnt from the logs.

Streams consecutive front frames of the datasets and trains `drivelog.flow.FlowNet` on them:
supervised by the true flow where the dataset carries it (`drivelog synth --labels`; only for a
pair one frame period apart, so that a dropped frame never pairs a label with the wrong image),
self-supervised elsewhere. Writes the model's weights as safetensors, the model configuration
and, with `heldout`, its end-point error beside DIS's in the file's metadata.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivelog import __version__, atomic
from drivelog.dataset import FLOW_LABEL, UnitImages, open_dataset
from drivelog.errors import DrivelogError
from drivelog.flow import WEIGHTS_VERSION, FlowNet, dis_flow, supervised_loss, unsupervised_loss
from drivelog.images import decode_flow, decode_jpeg
from drivelog.model import ModelConfig
from drivelog.storage import StoragePath, remove
from drivelog.trainer import Budget, first_and_final, pretrain, pretrain_checkpoint
from drivelog.weights import FLOW, FLOW_FORMAT, finished_summary, is_flow_weights, write_weights
from pipelines.config import PretrainConfig

#: Pairs further apart than this many median frame periods are not labelled by the later
#: frame's flow (a frame between them was dropped).
PAIR_GAP = 1.5
#: The flow loss's parts, in the order the progress line shows them.
PARTS = ("supervised", "photometric")

#: (dataset, log, unit, row of the first frame, log, unit, row of the second, labelled)
Pair = tuple[StoragePath, str, int, int, str, int, int, bool]


class FramePairs:
    """Every pair of consecutive front frames of an episode, shuffled per epoch: `first`,
    `second` (H, W, 3) uint8 RGB, `flow` (2, H, W) pixels and `valid` (H, W), `labelled`."""

    def __init__(self, datasets: Sequence[StoragePath], seed: int) -> None:
        self.pairs: list[Pair] = []
        self.with_flow: set[str] = set()  # the datasets that hold true flow
        for path in datasets:
            dataset = open_dataset(path)
            labelled = "flow" in dataset.labels
            if labelled:
                self.with_flow.add(str(dataset.path))
            frames = dataset.frames(join=False)
            same = frames["episode"].eq(frames["episode"].shift()).to_numpy()
            gap = frames["timestamp_ns"].diff().to_numpy()
            period = float(np.median(gap[same])) if same.any() else np.inf
            log, unit, row = (frames[c].to_numpy() for c in ("log", "unit", "image_row"))
            for i in np.flatnonzero(same):
                self.pairs.append(
                    (
                        dataset.path,
                        str(log[i - 1]),
                        int(unit[i - 1]),
                        int(row[i - 1]),
                        str(log[i]),
                        int(unit[i]),
                        int(row[i]),
                        bool(labelled and gap[i] <= PAIR_GAP * period),
                    )
                )
        if not self.pairs:
            raise DrivelogError(f"{', '.join(map(str, datasets))}: no consecutive front frames")
        self.seed = seed

    @property
    def labelled(self) -> int:
        return sum(int(p[-1]) for p in self.pairs)

    def sample(self, pair: Pair, units: dict[bool, UnitImages]) -> dict[str, torch.Tensor]:
        """One pair's tensors; `units` (from `readers`) reads the image files."""
        path, log0, unit0, row0, log1, unit1, row1, labelled = pair
        reader = units[str(path) in self.with_flow]
        first = decode_jpeg(bytes(reader(path, log0, unit0)["front"].iloc[row0]))
        table = reader(path, log1, unit1)
        second = decode_jpeg(bytes(table["front"].iloc[row1]))
        label = bytes(table[FLOW_LABEL].iloc[row1]) if labelled else b""
        h, w = first.shape[:2]
        flow, valid = decode_flow(label) if label else (np.zeros((2, h, w), np.float32), None)
        return {
            "first": torch.from_numpy(first),
            "second": torch.from_numpy(second),
            "flow": torch.from_numpy(flow),
            "valid": torch.from_numpy(valid if valid is not None else np.zeros((h, w), bool)),
            "labelled": torch.tensor(valid is not None),
        }

    @staticmethod
    def readers() -> dict[bool, UnitImages]:
        """Image-file readers for datasets with true flow and without."""
        return {True: UnitImages(["front", FLOW_LABEL], keep=8), False: UnitImages(["front"])}

    def pieces(self) -> tuple[int, str]:
        return len(self.pairs), "frame pairs"

    def stream(
        self, epoch: int, slot: int, slots: int, skip: int
    ) -> Iterator[dict[str, torch.Tensor]]:
        """Reader `slot` of `slots`: its share of the pairs, read unit by unit in a shuffled
        order of units; the first `skip` are not decoded."""
        order = np.random.default_rng([self.seed, epoch]).permutation(len(self.pairs))
        units = self.readers()
        mine = [self.pairs[int(i)] for i in order[slot::slots]]
        mine.sort(key=lambda p: (str(p[0]), p[4], p[5]))
        blocks = [mine[i : i + 256] for i in range(0, len(mine), 256)]
        rng = np.random.default_rng([self.seed, epoch, slot])
        for b in rng.permutation(len(blocks)):
            block = blocks[int(b)]
            for k in rng.permutation(len(block)):
                if skip:
                    skip -= 1
                    continue
                yield self.sample(block[int(k)], units)


def flow_errors(
    model: FlowNet, datasets: Sequence[StoragePath], limit: int = 200
) -> dict[str, Any]:
    """The end-point error (pixels, over every valid pixel) of the model's flow and of DIS's
    against the true flow, on up to `limit` labelled pairs of the datasets (evenly spaced)."""
    pairs = FramePairs(datasets, seed=0)
    chosen = [p for p in pairs.pairs if p[-1]]
    if not chosen:
        raise DrivelogError(f"{', '.join(map(str, datasets))}: no true optical flow to score")
    chosen = [chosen[int(i)] for i in np.linspace(0, len(chosen) - 1, min(limit, len(chosen)))]
    units = pairs.readers()
    sums = {"learned": 0.0, "dis": 0.0, "zero": 0.0}
    pixels = 0
    model.eval()
    device = model.rgb_mean.device
    for start in range(0, len(chosen), 16):  # the model predicts 16 pairs at a time
        samples = [pairs.sample(p, units) for p in chosen[start : start + 16]]
        with torch.no_grad():
            first, second = (
                torch.stack([s[k] for s in samples]).to(device) for k in ("first", "second")
            )
            learned = model.predict(first, second).cpu().numpy()
        for s, flow in zip(samples, learned, strict=True):
            truth, valid = s["flow"].numpy(), s["valid"].numpy()
            estimates = {
                "learned": flow,
                "dis": dis_flow(s["first"].numpy(), s["second"].numpy()),
                "zero": np.zeros_like(truth),
            }
            for name, estimate in estimates.items():
                sums[name] += float(np.linalg.norm(estimate - truth, axis=0)[valid].sum())
            pixels += int(valid.sum())
    return {"pairs": len(chosen), **{k: v / max(pixels, 1) for k, v in sums.items()}}


@atomic.writes_to("out", "pretrain", folder=False, inputs=("datasets", "heldout"))
def run_pretrain_flow(
    datasets: Sequence[StoragePath],
    out: Path,
    cfg: PretrainConfig | None = None,
    heldout: Sequence[StoragePath] = (),
    echo: Callable[[str], None] | None = None,
    *,
    resume: bool = False,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train the flow model on the datasets' front frame pairs; write FLOW; return a summary
    (with `heldout`: the end-point errors there, `flow_errors`), or, stopped by `stop_after`,
    `{"stopped_at": step}` (`resume` continues from the checkpoint beside FLOW)."""
    cfg = cfg or PretrainConfig()
    echo = echo or (lambda line: print(line, file=sys.stderr, flush=True))
    run = {"config": asdict(cfg), "datasets": [str(p.resolve()) for p in datasets]}
    done = finished_summary(out, "drivelog optical-flow weights", is_flow_weights, run, resume)
    if done is not None:
        echo(f"{out}: already trained ({cfg.steps} steps)")
        return done
    torch.manual_seed(cfg.seed)
    model_cfg = ModelConfig(kind="mvf", channel_scale=cfg.channel_scale)
    pairs = FramePairs(datasets, cfg.seed)
    echo(f"flow: {len(pairs.pairs)} frame pairs, {pairs.labelled} with true flow")
    model = FlowNet(model_cfg.scaled)

    empty = "no frame pairs to train on"
    budget = Budget(
        cfg,
        out,
        run,
        False,
        empty,
        "pretrain flow step",
        "pairs",
        resume=resume,
        stop_after=stop_after,
    )
    fitted = pretrain(model, pairs, _flow_loss, PARTS, budget, echo)
    if fitted.not_written is not None:
        return fitted.not_written
    summary: dict[str, Any] = {
        "format": FLOW_FORMAT,
        "format_version": WEIGHTS_VERSION,
        "drivelog_version": __version__,
        "config": run["config"],
        "model_config": model_cfg.to_dict(),
        "datasets": run["datasets"],
        "pairs": {"all": len(pairs.pairs), "labelled": pairs.labelled},
        "losses": first_and_final(fitted.parts, PARTS),
    }
    if heldout:
        summary["end_point_error"] = {
            "datasets": [str(p.resolve()) for p in heldout],
            **flow_errors(model, heldout),
        }
    write_weights(out, FLOW, model, summary)
    remove(pretrain_checkpoint(out))
    return summary


def _flow_loss(
    model: torch.nn.Module, batch: dict[str, torch.Tensor]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Supervised on the labelled pairs of the batch, photometric on the rest; the loss and
    the parts the batch had."""
    labelled = batch["labelled"]
    loss = batch["first"].new_zeros((), dtype=torch.float32)
    parts = {}
    if labelled.any():
        flows = model(batch["first"][labelled], batch["second"][labelled])
        part = supervised_loss(flows, batch["flow"][labelled], batch["valid"][labelled])
        parts["supervised"] = part
        loss = loss + part * labelled.float().mean()
    if not labelled.all():
        rest = ~labelled
        part = unsupervised_loss(model, batch["first"][rest], batch["second"][rest])
        parts["photometric"] = part
        loss = loss + part * rest.float().mean()
    return loss, parts
