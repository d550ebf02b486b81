"""The chain from drives to a driven model, declared once: each step's inputs, its output, its
record, and the one rule that a step whose record matches is current and is not done again.

| step | inputs | output | record: current when it matches |
|---|---|---|---|
| `logs` | a SynthConfig | LOG, its profile, DBC, truth | the truth beside LOG: config, drivelog |
| `dataset` | logs, a profile | DATASET | dataset.json: the logs, by content (ingest); |
| | | | routes.json, balance.json: their config and the frames' (annotate-routes, balance) |
| `shards` | datasets | SHARDS | manifest.json: the config and each dataset's identity |
| `perception` | datasets | WEIGHTS | the file's metadata: the config (and as many datasets) |
| `flow` | datasets | FLOW | the file's metadata: the config, the format version |
| `features` | SHARDS, WEIGHTS | SHARDS/features/ | features.json: the encoder and the shards |
| `run` | SHARDS, weights | RUN | run.json: the config (an unfinished run resumes from its |
| | | | last checkpoint: drivelog train --resume) |
| `drives` | runs | DRIVES | results.json and each attempt's record (an unfinished set goes on) |

`drivelog demo`, `drivelog experiment` and its DAgger rounds are plans over these steps; no
other module of `pipelines/` imports a stage to chain it (tests/test_layout.py). A step whose
output is there but was made from other inputs is refused in one line (`advice` says what to
do: the experiment's finished runs were trained on what is there). A `Chain(fresh=True)` (the
demo, which owns its folder whole and shows every stage at work) makes every step again but
ingest, annotate-routes and balance, which skip what is current as they always do.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from drivelog.config import ClosedLoopConfig, ExportConfig, RouteConfig, SynthConfig, TrainConfig
from drivelog.dataset import RECORD as DATASET_RECORD
from drivelog.dataset import open_dataset
from drivelog.drive.policies import one_thread
from drivelog.errors import DrivelogError
from drivelog.progress import Progress
from drivelog.records import as_recorded, fingerprint
from drivelog.runs import has_record
from drivelog.shards import ShardManifest, is_shards, read_manifest, refuse_stale
from drivelog.storage import StoragePath
from drivelog.train import read_metadata
from drivelog.weights import is_current_flow_weights, is_perception_weights
from pipelines.balance import run_balance
from pipelines.config import BalanceConfig, IngestConfig, PretrainConfig
from pipelines.drive import CORES, run_drive
from pipelines.evaluate import run_evaluate
from pipelines.executor import ExecutorConfig, Failure, open_executor
from pipelines.export import run_export
from pipelines.features import run_features
from pipelines.ingest import run_ingest
from pipelines.pretrain import run_pretrain
from pipelines.pretrain_flow import run_pretrain_flow
from pipelines.routes import run_routes
from pipelines.synth import SynthOutputs, made_by_synth, made_with, run_synth
from pipelines.train import run_train
from pipelines.view import run_view


@dataclass(frozen=True)
class DatasetSteps:
    """What the dataset step's three stages returned: ingest's, annotate-routes' and
    balance's records."""

    ingest: dict[str, Any]
    routes: dict[str, Any]
    balance: dict[str, Any]


def _quiet(line: str) -> None:
    """An echo for the stages whose progress a plan does not show."""


def _made_from(path: Path, cfg: PretrainConfig, datasets: Sequence[Path]) -> bool:
    """Whether pretrained weights' record (the file's metadata) names this config and as many
    datasets. Their paths are not compared (a plan's folder may have moved with its weights),
    nor their content, which the weights do not record: a plan checks its shards, made from
    the same datasets, first."""
    meta = read_metadata(path)
    there = json.loads(meta.get("config", "null")), len(json.loads(meta.get("datasets", "[]")))
    return there == (as_recorded(asdict(cfg)), len(datasets))


@dataclass(frozen=True)
class RunSpec:
    """One run of `Chain.runs`: `Chain.run`'s arguments."""

    shards: Path
    out: Path
    cfg: TrainConfig
    perception: Path | None = None
    flow: Path | None = None
    init_run: Path | None = None


def _train_alone(task: tuple[Chain, RunSpec]) -> Path:
    """One of `Chain.runs`, wherever it runs: on one thread, so that its sums are added in the
    same order in a worker here, in this process and in a Ray task."""
    chain, spec = task
    with one_thread():
        return chain.run(
            spec.shards,
            spec.out,
            spec.cfg,
            perception=spec.perception,
            flow=spec.flow,
            init_run=spec.init_run,
        )


@dataclass(frozen=True)
class Chain:
    """The steps, each skipped when current, unless `fresh`: then each is made again.
    `executor`: where `runs` and `drives` run their tasks (default: a process per core here)."""

    echo: Callable[[str], None] = _quiet
    fresh: bool = False
    advice: str = "give another --out"
    executor: ExecutorConfig | None = None

    def _executor(self) -> ExecutorConfig:
        return self.executor or ExecutorConfig("local", CORES)

    def _current(self, output: Path, made: bool, matches: Callable[[], bool]) -> bool:
        """Whether a step's output is current: there (`made`), and its record `matches`;
        one made from other inputs is refused."""
        if self.fresh or not made:
            return False
        if not matches():
            raise DrivelogError(f"{output}: made from other inputs or settings; {self.advice}")
        return True

    def logs(self, out: Path, cfg: SynthConfig, progress: Progress | None = None) -> SynthOutputs:
        """A synthetic drive as an MCAP log, with its profile, DBC and ground truth; made
        again whenever its record does not match (nothing is trained on a log itself)."""
        made = None if self.fresh else made_by_synth(out, cfg)
        if made is not None:
            return made
        return run_synth(out, "mcap", cfg, force=True, progress=progress)

    def synth_logs(
        self, planned: list[tuple[Path, SynthConfig]], dataset: Path
    ) -> list[SynthOutputs]:
        """The synthetic drives that `dataset` is ingested from (`logs` each). Where the dataset
        is there and a drive there was made with other settings, refused before any drive is
        made again: the dataset step would refuse what they are made into, minutes later."""
        if not self.fresh and (dataset / DATASET_RECORD).is_file():
            for log, cfg in planned:
                if log.exists() and not made_with(log, cfg):
                    raise DrivelogError(
                        f"{log}: made with other settings, and {dataset} from it; {self.advice}"
                    )
        return [self.logs(log, cfg) for log, cfg in planned]

    def dataset(
        self,
        logs: list[Path],
        profile: Path,
        out: Path,
        routes: RouteConfig | None = None,
        balance: BalanceConfig | None = None,
        ingest: IngestConfig | None = None,
        progress: Progress | None = None,
    ) -> DatasetSteps:
        """Logs ingested, annotated with route commands and balanced. The ingest is current
        when the dataset holds these logs by content (a folder moved with its logs is still
        current: ingest's own rule goes by path); annotate-routes and balance skip themselves
        when their records match."""

        def matches() -> bool:
            there = [(i["size"], i["sha256"]) for i in open_dataset(out).record["inputs"]]
            given = [(f["size"], f["sha256"]) for f in map(fingerprint, logs)]
            return sorted(there) == sorted(given)

        if self._current(out, (out / DATASET_RECORD).is_file(), matches):
            record = open_dataset(out).record
        else:
            record = run_ingest(logs, profile, out, ingest or IngestConfig(), progress)
        return DatasetSteps(record, run_routes(out, cfg=routes), run_balance(out, balance))

    def shards(
        self,
        train: list[Path],
        out: Path,
        test: list[Path],
        cfg: ExportConfig,
        progress: Progress | None = None,
    ) -> ShardManifest:
        """The datasets exported to training shards (test split from `test`)."""

        def matches() -> bool:
            # By content, not by path: an experiment's folder may have moved since.
            manifest = read_manifest(out)
            refuse_stale(out, manifest, [*train, *test], self.advice)
            made = [len(manifest.data["datasets"][split]) for split in ("train", "test")]
            same = manifest.data.get("config") == as_recorded(asdict(cfg))
            return same and made == [len(train), len(test)]

        if self._current(out, is_shards(out), matches):
            return read_manifest(out)
        return run_export(train, out, test=test, cfg=cfg, progress=progress)

    def perception(
        self,
        train: list[Path],
        out: Path,
        cfg: PretrainConfig,
        echo: Callable[[str], None] = _quiet,
    ) -> dict[str, Any]:
        """The encoder pretrained on the training datasets' images; the weights' record.
        An interrupted pretraining goes on from its checkpoint (drivelog pretrain --resume's
        rule: one of another configuration is refused). `echo` takes its progress lines."""
        if self._current(out, is_perception_weights(out), lambda: _made_from(out, cfg, train)):
            return {k: json.loads(v) for k, v in read_metadata(out).items()}
        return run_pretrain(train, out, cfg, echo=echo, resume=not self.fresh)

    def flow(self, train: list[Path], out: Path, cfg: PretrainConfig, heldout: list[Path]) -> Path:
        """MVF's flow model, pretrained on the training data, scored on `heldout`'s true flow;
        an interrupted pretraining goes on from its checkpoint, as perception's does."""
        if not self._current(
            out, is_current_flow_weights(out), lambda: _made_from(out, cfg, train)
        ):
            run_pretrain_flow(train, out, cfg, heldout=heldout, echo=_quiet, resume=not self.fresh)
        return out

    def features(
        self,
        shards: Path,
        weights: Path,
        channel_scale: float,
        cameras: list[str],
        flow: Path | None = None,
    ) -> dict[str, Any]:
        """The frozen encoder's output over every frame of the shards for `cameras` (and with
        `flow`, MVF's motion features: drivelog features), which skips itself when its record
        matches."""
        return run_features(
            shards, weights, channel_scale=channel_scale, cameras=cameras, flow=flow, echo=_quiet
        )

    def run(
        self,
        shards: Path,
        out: Path,
        cfg: TrainConfig,
        *,
        perception: Path | None = None,
        flow: Path | None = None,
        init_run: Path | None = None,
        echo: Callable[[str], None] = _quiet,
    ) -> Path:
        """A policy trained on the shards: a finished run of this config is current, an
        unfinished one resumes, one of another config is refused (drivelog train's rule)."""
        run_train(
            shards,
            out,
            cfg,
            resume=not self.fresh and has_record(out),
            force=self.fresh,
            perception_weights=perception,
            flow_weights=flow,
            init_run=init_run,
            echo=echo,
        )
        return out

    def runs(self, specs: list[RunSpec]) -> None:
        """Independent runs (none starts from another of them), trained at once as the
        executor's tasks, each on one torch thread (`Chain.run` each: a finished run is current,
        an unfinished one resumes). Echoes each as it finishes; a run that fails stops none of
        the others, and then this raises with every failure's line."""
        tasks = [(replace(self, echo=_quiet), spec) for spec in specs]
        failed = []
        with open_executor(self._executor(), ["pipelines.chain"]) as running:
            for done, (index, result) in enumerate(running.map(_train_alone, tasks), start=1):
                if isinstance(result, Failure):
                    failed.append(f"{specs[index].out}: {result.error}")
                else:
                    self.echo(f"[{done}/{len(specs)}] trained {specs[index].out.name}")
        if failed:
            raise DrivelogError("; ".join(failed))

    def evaluate(
        self, runs: list[Path], shards: Path, progress: Progress | None = None
    ) -> dict[str, Any]:
        """Open loop on the test split, against the constant predictor."""
        return run_evaluate(runs, shards, "test", progress=progress)

    def drives(
        self,
        policies: list[str],
        out: Path,
        cfg: ClosedLoopConfig | None = None,
        *,
        shards: Path | None = None,
        logs: bool = False,
        log_seconds: Mapping[str, float] | None = None,
    ) -> dict[str, Any]:
        """The policies driven closed loop, an attempt a task of the executor (default: one per
        core here); the scores. The attempts already driven with these settings are current
        (drivelog drive's rule)."""
        return run_drive(
            policies,
            out,
            cfg,
            shards=shards,
            force=self.fresh,
            logs=logs,
            log_seconds=log_seconds,
            echo=self.echo,
            executor=self._executor(),
        )

    def recording(self, target: Path) -> StoragePath:
        """A Rerun recording of a dataset or run (drivelog view)."""
        return run_view(target)
