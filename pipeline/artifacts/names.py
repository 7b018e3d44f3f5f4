"""Names that several stages and the report write or look up: one definition each."""

from __future__ import annotations

from pathlib import Path

SOURCE_DOMAIN = "mujoco"
"""The training simulator at nominal parameters: every gap is measured from it."""

BASELINES_DIR = Path(__file__).resolve().parents[2] / "reports" / "baselines"
"""The committed regression baselines, ``<experiment>.json`` (kept in the repository's reports/)."""


def experiment_name(name: str | None, task: str) -> str:
    """An output's experiment name: the config's ``experiment.name``, or the task for outputs
    evaluated without a training config (or before the name was recorded)."""
    return name or task
