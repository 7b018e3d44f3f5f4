"""The committed regression baselines: ``reports/baselines/<experiment>.json``.

A baseline keeps, per target, the gap with its CI and the per-episode normalised scores it came
from, and the source success with the floor below which the source regresses (see :mod:`pipeline.gate`).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.artifacts.core import (
    ESTIMATE,
    INT,
    NUMBER,
    STR,
    ListOf,
    MappingOf,
    Nested,
    Record,
    key,
    read_record,
    record,
    write_record,
)
from pipeline.metrics import Estimate


@record
class BaselineSource(Record):
    success: float = key(NUMBER)
    """Source success rate of the baseline evaluation (0 to 1)."""
    success_floor: float = key(NUMBER)
    """The source regresses below this success rate."""
    scores: tuple[float, ...] = key(ListOf(NUMBER))
    """Per-episode normalised source scores, in episode order (rounded to 6 decimals)."""


@record
class BaselineTarget(Record):
    gap: Estimate = key(ESTIMATE)
    """The baseline's transfer gap to this target, with its CI."""
    success: float = key(NUMBER)
    """Target success rate of the baseline evaluation (0 to 1)."""
    scores: tuple[float, ...] = key(ListOf(NUMBER))
    """Per-episode normalised target scores, in episode order (pairs with the source's)."""


@record
class Baseline(Record):
    """One experiment's baseline."""

    SCHEMA_VERSION = 1

    experiment: str = key(STR)
    robot: str = key(STR)
    task: str = key(STR)
    evaluation_seed: int | None = key(INT, optional=True)
    """The baseline evaluation's seed: an evaluation with the same seed pairs episode by episode."""
    episodes: int = key(INT)
    """Paired episodes per target."""
    created_utc: str = key(STR)
    """When it was written, ``YYYY-MM-DDTHH:MM:SSZ``."""
    source: BaselineSource = key(Nested(BaselineSource))
    targets: dict[str, BaselineTarget] = key(MappingOf(Nested(BaselineTarget)))


def baseline_path(baselines_dir: Path, experiment: str) -> Path:
    return Path(baselines_dir) / f"{experiment}.json"


def read_baseline(path: Path) -> Baseline:
    return read_record(Baseline, Path(path))


def write_baseline(path: Path, baseline: Baseline) -> None:
    write_record(Path(path), baseline, indent=1, newline=True)
