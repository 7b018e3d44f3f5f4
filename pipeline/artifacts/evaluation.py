"""The evaluate stage's files: ``summary.json``, ``episodes.parquet``, ``trajectories.parquet`` and
``parity.json`` of an evaluation folder (``robot.urdf`` is a copy; ``manifest.json`` is provenance).

Scores are normalised per episode: 0 = the zero-action policy on the same episode, 1 = the
per-step reward maximum at every step. Gaps are source minus target scores.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.artifacts.core import (
    BOOL,
    ESTIMATE,
    INT,
    NUMBER,
    STR,
    Choice,
    ListOf,
    MappingOf,
    Nested,
    Nullable,
    Record,
    key,
    read_object,
    read_record,
    read_table,
    record,
    write_record,
    write_table,
)
from pipeline.artifacts.names import experiment_name
from pipeline.metrics import Estimate

if TYPE_CHECKING:
    import pandas as pd

EVALUATION_SUMMARY = "summary.json"
EPISODES = "episodes.parquet"
TRAJECTORIES = "trajectories.parquet"
PARITY = "parity.json"
MANIFEST = "manifest.json"

EPISODE_COLUMNS = (
    "domain",
    "backend",
    "profile",
    "parameter",
    "severity",
    "parameters",
    "episode",
    "seed",
    "return",
    "normalised_score",
    "success",
    "length",
    "termination",
    "torque_saturation",
    "action_smoothness",
)
"""Columns of ``episodes.parquet``, one row per episode and domain: the domain, its backend, the
reality profile ('' if none), the robustness-sweep parameter and severity ('' and NaN outside a
sweep), the profile's parameters as JSON, the episode index (episodes pair across domains by it),
the evaluation seed, the return, the normalised score, success, length in control steps, the
termination reason, the fraction of steps at the torque limit and the mean squared action change.
Then, for a task that declares evaluation metrics (``Task.evaluation_metrics``: locomotion's falls,
tracking errors, foot slip, energy), one :func:`metric_column` each; their units and definitions
are in ``summary.json``'s ``metric_definitions``. Fixed-base tasks have none."""
METRIC_PREFIX = "metric/"


def metric_column(name: str) -> str:
    return f"{METRIC_PREFIX}{name}"


TRAJECTORY_COLUMNS = ("domain", "backend", "episode", "step", "time_s", "reward")
"""Leading columns of ``trajectories.parquet``, one row per (domain, episode, control step); then one
:func:`joint_position_column` per joint (rad or m) and one :func:`action_column` per actuated joint
(normalised action); for a floating-base robot then :data:`BASE_POSE_COLUMNS`, one
:func:`foot_force_column` and one :func:`foot_contact_column` per foot."""
JOINT_POSITION_PREFIX = "q/"
ACTION_PREFIX = "a/"
BASE_POSE_COLUMNS = (*(f"base_pos_{axis}" for axis in "xyz"), *(f"base_quat_{part}" for part in "wxyz"))
"""A floating-base robot's trajectory columns after the actions: the base frame (``robot.base_link``) at
the state each step reached, its origin in m in the world frame and its orientation as a unit
quaternion, scalar first, body to world (``pipeline.sim.base.BaseState``). Fixed-base robots have none."""
FOOT_FORCE_PREFIX = "foot_force_n/"
"""Then per foot (``robot.feet`` order) the ground's normal force on it at the step's last physics step (N)..."""
FOOT_CONTACT_PREFIX = "foot_contact/"
"""... and then per foot whether it was in contact (normal force > 0), bool."""


def joint_position_column(joint: str) -> str:
    return f"{JOINT_POSITION_PREFIX}{joint}"


def action_column(joint: str) -> str:
    return f"{ACTION_PREFIX}{joint}"


def foot_force_column(foot: str) -> str:
    return f"{FOOT_FORCE_PREFIX}{foot}"


def foot_contact_column(foot: str) -> str:
    return f"{FOOT_CONTACT_PREFIX}{foot}"


def trajectory_feet(trajectories: pd.DataFrame) -> list[str]:
    """The feet whose contacts a trajectories table holds, in column order ([] for a fixed-base robot)."""
    return [c.removeprefix(FOOT_CONTACT_PREFIX) for c in trajectories.columns if c.startswith(FOOT_CONTACT_PREFIX)]


@record
class SuccessDrop(Record):
    """Source and target success rates (Wilson intervals) and their paired difference."""

    source: Estimate = key(ESTIMATE)
    """Source success rate (0 to 1)."""
    target: Estimate = key(ESTIMATE)
    """Target success rate (0 to 1)."""
    drop: Estimate = key(ESTIMATE)
    """Source minus target success rate, paired-bootstrap CI."""


@record
class SourceSummary(Record):
    """The source domain's own numbers."""

    domain: str = key(STR)
    """Its name (:data:`pipeline.artifacts.SOURCE_DOMAIN`)."""
    mean_score: Estimate = key(ESTIMATE)
    """Mean normalised score, bootstrap CI."""
    success: Estimate = key(ESTIMATE)
    """Success rate (0 to 1), Wilson interval."""
    metrics: dict[str, Estimate] | None = key(MappingOf(ESTIMATE), optional=True)
    """Per evaluation metric (:attr:`EvaluationSummary.metric_definitions`): its value over the source's
    episodes with a CI (absent for tasks without evaluation metrics)."""


@record
class MetricDefinition(Record):
    """What an evaluation metric is (the task module's definition, copied so that reports read files alone)."""

    unit: str = key(STR)
    """'' for a share."""
    definition: str = key(STR)
    summary: str = key(Choice(("mean", "share", "ratio")))
    """How a domain's episodes summarise: 'mean' (bootstrap CI), 'share' (Wilson interval) or
    'ratio' (sum of one metric over the sum of another, bootstrap CI)."""


@record
class MetricComparison(Record):
    """One evaluation metric in a target, against the source over the paired episodes."""

    value: Estimate = key(ESTIMATE)
    """The target's value with its CI (as the source's: :attr:`MetricDefinition.summary`)."""
    difference: Estimate = key(ESTIMATE)
    """Target minus source (positive: more falls, error, slip or energy in the target), paired-bootstrap CI."""


@record
class TargetSummary(Record):
    """One target domain against the source, over paired episodes."""

    episodes: int = key(INT)
    """Episodes in this target (the same count as the source: they pair by index)."""
    mean_score: Estimate = key(ESTIMATE)
    """Mean normalised score in the target, bootstrap CI."""
    success: Estimate = key(ESTIMATE)
    """Success rate in the target (0 to 1), Wilson interval."""
    gap: Estimate = key(ESTIMATE)
    """Transfer gap: mean source minus mean target normalised score, paired-bootstrap CI."""
    ratio: Estimate = key(ESTIMATE)
    """Mean target over mean source score (1: nothing lost), paired-bootstrap CI."""
    success_drop: SuccessDrop = key(Nested(SuccessDrop))
    """Success in the source and the target and their difference."""
    diverged: int = key(INT)
    """Target episodes whose simulation diverged."""
    terminations: dict[str, int] = key(MappingOf(INT))
    """Episodes per termination reason, most frequent first."""
    metrics: dict[str, MetricComparison] | None = key(MappingOf(Nested(MetricComparison)), optional=True)
    """Per evaluation metric: the target's value and its paired difference from the source (absent
    for tasks without evaluation metrics)."""


@record
class BreakingPointCI(Record):
    """The bootstrap interval of a robustness curve's breaking point (:func:`pipeline.metrics.robustness_curve`)."""

    low: float | None = key(Nullable(NUMBER))
    """The 2.5th percentile of the breaking severity over episode resamples, the break closest to
    nominal (null: beyond the grid, more than 97.5 % of the resamples never break)."""
    high: float | None = key(Nullable(NUMBER))
    """The 97.5th percentile, the break furthest from nominal (null: beyond the grid, at least
    2.5 % of the resamples never break within it)."""
    no_break_fraction: float = key(NUMBER)
    """Share of the resamples whose curve never breaks within the grid."""


@record
class RobustnessCurve(Record):
    """Mean score in the reality proxy as one parameter grows from nominal."""

    severities: tuple[float, ...] = key(ListOf(NUMBER))
    """The parameter's values, nominal first (in the parameter's own unit)."""
    mean_scores: tuple[float, ...] = key(ListOf(NUMBER))
    """Mean normalised score at each severity."""
    ci_low: tuple[float, ...] | None = key(ListOf(NUMBER), optional=True)
    """Lower bound of each point's 95 % bootstrap CI over episodes (absent in older outputs)."""
    ci_high: tuple[float, ...] | None = key(ListOf(NUMBER), optional=True)
    """Upper bound of each point's 95 % bootstrap CI over episodes (absent in older outputs)."""
    auc: float = key(NUMBER)
    """Area under the mean-score curve by the trapezoid rule, severities rescaled to [0, 1] by their
    distance from nominal: a flat curve at score s has AUC s; on an uneven grid a point weighs by the
    width of its trapezoids (not the plain mean score over the grid)."""
    breaking_point: float | None = key(Nullable(NUMBER))
    """The first severity whose score falls below BREAKING_FRACTION x nominal (null: none)."""
    breaking_point_ci: BreakingPointCI | None = key(Nested(BreakingPointCI), optional=True)
    """The breaking point's bootstrap interval over episodes (absent in older outputs)."""
    nominal_score: float = key(NUMBER)
    """The score at the first (nominal) severity."""


@record
class FirstBreak(Record):
    """Which robustness parameter breaks the policy first: the sweep whose breaking point is the smallest
    fraction of the way from nominal to its grid's last severity, |b - s0| / |s_last - s0| (the rescaled
    axis the AUC is taken on); a tie goes to the sweep whose score at its break is the smaller
    fraction of its nominal score."""

    parameter: str | None = key(Nullable(STR))
    """The sweep that breaks first (null: none breaks within its grid)."""
    breaking_point: float | None = key(Nullable(NUMBER))
    """Its breaking point, in the parameter's own unit."""
    rescaled_severity: float | None = key(Nullable(NUMBER))
    """Its breaking point on the rescaled axis (0 nominal, 1 the grid's last severity)."""
    first_share: float | None = key(Nullable(NUMBER))
    """Share of bootstrap resamples of the paired sweep episodes in which it breaks first or tied
    first (null when nothing breaks)."""
    rescaled: dict[str, float | None] = key(MappingOf(Nullable(NUMBER)))
    """Every sweep's rescaled breaking point (null: no break within its grid), earliest first."""


@record
class EvaluationSummary(Record):
    """``<eval>/summary.json``: one policy in every target domain."""

    SCHEMA_VERSION = 1

    experiment: str | None = key(STR, optional=True)
    """The experiment's name (absent in outputs evaluated before the gate existed): see :attr:`name`."""
    policy: str = key(STR)
    """The policy folder evaluated, as the evaluate stage was given it."""
    task: str = key(STR)
    robot: str = key(STR)
    episodes: int = key(INT)
    """Paired episodes per target domain."""
    seed: int = key(INT)
    """Evaluation seed: the same seed gives the same initial states, goals and noise draws."""
    source: SourceSummary = key(Nested(SourceSummary))
    targets: dict[str, TargetSummary] = key(MappingOf(Nested(TargetSummary)))
    """Per target domain (mujoco-dr, pybullet, proxy-<profile>, ...), in evaluation order."""
    robustness: dict[str, RobustnessCurve] = key(MappingOf(Nested(RobustnessCurve)))
    """Per swept parameter ({} when evaluated without sweeps)."""
    first_break: FirstBreak | None = key(Nested(FirstBreak), optional=True)
    """Which robustness parameter breaks the policy first (absent without sweeps, and in older outputs)."""
    metric_definitions: dict[str, MetricDefinition] | None = key(MappingOf(Nested(MetricDefinition)), optional=True)
    """The task's evaluation metrics, name -> unit and definition (absent for tasks without any:
    fixed-base tasks)."""
    replay_rms: dict[str, float] = key(MappingOf(NUMBER))
    """Per backend: RMS joint-position difference (rad or m) from MuJoCo when one recorded action
    sequence is replayed open loop."""
    parity_passed: bool | None = key(BOOL, optional=True)
    """Whether the backend parity table (parity.json) passed (absent in older outputs)."""
    parity_override: bool | None = key(BOOL, optional=True)
    """True when parity failed and the gaps were reported anyway (``evaluate --allow-parity-failure``):
    the report flags every row and the gate fails the evaluation. Absent means false: see
    :attr:`parity_overridden`."""
    robustness_omitted: dict[str, str] | None = key(MappingOf(STR), optional=True)
    """Robustness sweeps left out because they cannot act on this robot or task: parameter -> why
    (absent means none: see :attr:`omitted_sweeps`)."""

    @property
    def parity_overridden(self) -> bool:
        """Whether these numbers were reported over a failed parity check."""
        return bool(self.parity_override)

    @property
    def omitted_sweeps(self) -> dict[str, str]:
        """Robustness sweeps left out, parameter -> why ({} when none were)."""
        return dict(self.robustness_omitted or {})

    @property
    def name(self) -> str:
        """The experiment's name, or the task when none was recorded."""
        return experiment_name(self.experiment, self.task)


@record
class ParityRow(Record):
    """One check of the backend parity table."""

    condition: str = key(STR)
    """The parameters the engines ran with (nominal or a perturbation)."""
    check: str = key(STR)
    """What was compared: accelerations or a rollout."""
    pair: tuple[str, ...] = key(ListOf(STR))
    """The two backends compared."""
    error: float = key(NUMBER)
    """Relative acceleration error, or the largest rollout joint-position difference (rad or m)."""
    tolerance: float = key(NUMBER)
    """The error it must stay below, in the same unit."""
    passed: bool = key(BOOL)
    dropped: tuple[str, ...] = key(ListOf(STR))
    """Parameters a backend cannot express, left out of this check."""
    note: str = key(STR)


@record
class ParityRecord(Record):
    """``<eval>/parity.json`` (and ``parity --json``): the backend parity table of a robot."""

    robot: str = key(STR)
    passed: bool = key(BOOL)
    """Every row passed."""
    rows: tuple[ParityRow, ...] = key(ListOf(Nested(ParityRow)))


def read_evaluation_summary(eval_dir: Path) -> EvaluationSummary:
    return read_record(EvaluationSummary, Path(eval_dir) / EVALUATION_SUMMARY)


def read_episodes(eval_dir: Path) -> pd.DataFrame:
    return read_table(Path(eval_dir) / EPISODES, EPISODE_COLUMNS)


def read_trajectories(eval_dir: Path, required: bool = True) -> pd.DataFrame | None:
    return read_table(Path(eval_dir) / TRAJECTORIES, TRAJECTORY_COLUMNS, required)


def read_parity(eval_dir: Path, required: bool = True) -> ParityRecord | None:
    return read_record(ParityRecord, Path(eval_dir) / PARITY, required)


def read_manifest(folder: Path, required: bool = True) -> dict | None:
    """Any stage's ``manifest.json``, verbatim (see :func:`pipeline.artifacts.write_manifest`)."""
    return read_object(Path(folder) / MANIFEST, required)


def write_parity(path: Path, parity: ParityRecord | Mapping) -> None:
    """A parity table as JSON at ``path`` (``parity.json`` of an evaluation, or ``parity --json``)."""
    if not isinstance(parity, ParityRecord):
        parity = ParityRecord.from_dict(dict(parity), path)
    write_record(path, parity, indent=2)


def write_evaluation(
    out_dir: Path,
    summary: EvaluationSummary,
    episodes: pd.DataFrame,
    trajectories: pd.DataFrame,
    parity: ParityRecord | Mapping,
) -> None:
    """The evaluate stage's numbers into ``out_dir`` (its temporary folder): ``episodes.parquet``,
    ``trajectories.parquet``, ``parity.json`` and, last, ``summary.json``."""
    out_dir = Path(out_dir)
    write_table(out_dir / EPISODES, episodes, EPISODE_COLUMNS)
    write_table(out_dir / TRAJECTORIES, trajectories, TRAJECTORY_COLUMNS)
    write_parity(out_dir / PARITY, parity)
    write_record(out_dir / EVALUATION_SUMMARY, summary, indent=2)
