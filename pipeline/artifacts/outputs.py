"""Output folders whose kind is not known in advance (the report takes evaluate or sweep folders)."""

from __future__ import annotations

from pathlib import Path

from pipeline.artifacts.core import ArtifactError, At, read_json
from pipeline.artifacts.evaluation import EVALUATION_SUMMARY, EvaluationSummary
from pipeline.artifacts.sweep import SweepSummary


def read_result_summary(folder: Path) -> EvaluationSummary | SweepSummary:
    """The summary of an evaluate or a sweep output folder, told apart by its content."""
    path = Path(folder) / EVALUATION_SUMMARY  # the sweep summary has the same name
    data = read_json(path)
    if isinstance(data, dict) and "cells" in data:
        return SweepSummary.from_dict(data, At(str(path)))
    if isinstance(data, dict) and "targets" in data:
        return EvaluationSummary.from_dict(data, At(str(path)))
    raise ArtifactError(f"{path}: neither an evaluate nor a sweep summary")
