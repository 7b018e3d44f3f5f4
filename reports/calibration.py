"""The report's "Calibration" section: a calibrate output folder, read from its files alone.

A folder counts as calibration input when it holds calibrate's ``params.json`` and ``summary.json``
(``pipeline.stages.calibrate``). It reaches a report two ways: passed to ``report --in`` itself, or
as the calibrated nominal of an evaluated policy (its ``config.json``'s ``nominal.path``: the
params.json the policy was trained on, whose folder is the calibration). Neither: no section, and
the report is what it was.

The section holds the fitted parameters against the truth (when the logs came from ``record``,
whose sidecar names the profile: calibrate scores each parameter), with 95 % intervals and whether
each covers the truth; the held-out RMSE before and after; and the held-out windows overlaid --
measured, the nominal model's prediction and the calibrated one's -- from
``heldout_predictions.parquet`` (calibrate writes it since the report section exists).
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from reports.inputs import Evaluation, ReportError

PARAMS, SUMMARY, PREDICTIONS = "params.json", "summary.json", "heldout_predictions.parquet"
MODELS = ("measured", "nominal", "calibrated")
COLORS = {"measured": "#222222", "nominal": "#d62728", "calibrated": "#1f77b4"}
OVERLAY_SECONDS = 6.0
"""Held-out time shown per overlay (the first run's first windows)."""


@dataclass(frozen=True)
class Calibration:
    path: Path
    summary: dict
    predictions: pd.DataFrame | None
    used_by: tuple[str, ...] = ()
    """The evaluated policies trained on this calibration's parameters (labels)."""


def is_calibration(path: Path) -> bool:
    return (Path(path) / PARAMS).is_file() and (Path(path) / SUMMARY).is_file()


def read_calibration(path: Path, used_by: tuple[str, ...] = ()) -> Calibration:
    """A calibrate folder; ReportError naming the file when its summary is not calibrate's."""
    path = Path(path)
    try:
        summary = json.loads((path / SUMMARY).read_text())
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path / SUMMARY}: cannot be read ({exc})") from None
    missing = [k for k in ("robot", "parameters", "delay_steps") if not isinstance(summary, dict) or k not in summary]
    if missing:
        raise ReportError(f"{path / SUMMARY}: not a calibrate summary (missing {', '.join(missing)})")
    predictions = pd.read_parquet(path / PREDICTIONS) if (path / PREDICTIONS).is_file() else None
    return Calibration(path, summary, predictions, used_by)


def of_evaluations(evaluations: list[Evaluation]) -> list[Calibration]:
    """The calibrations the evaluated policies were trained on (config.json's ``nominal``), one per folder."""
    found: dict[Path, list[str]] = {}
    for e in evaluations:
        config = (e.policy_dir / "config.json") if e.policy_dir else None
        if config is None or not config.is_file():
            continue
        nominal = json.loads(config.read_text()).get("nominal")
        if isinstance(nominal, dict) and isinstance(nominal.get("path"), str):
            found.setdefault(Path(nominal["path"]).parent, []).append(e.label)
    return [
        read_calibration(p, tuple(labels)) if is_calibration(p) else _missing(p, labels) for p, labels in found.items()
    ]


def _missing(path: Path, labels: list[str]) -> Calibration:
    """A policy's calibration folder that is gone: the section says so instead of failing."""
    return Calibration(path, {}, None, tuple(labels))


def context(calibrations: list[Calibration]) -> list[dict]:
    """What the template shows per calibration: parameter rows, held-out RMSE, delay and lag."""
    out = []
    for c in calibrations:
        s = c.summary
        held = s.get("heldout") or {}
        out.append(
            {
                "path": str(c.path),
                "found": bool(s),
                "used_by": list(c.used_by),
                "robot": s.get("robot", ""),
                "logs": s.get("logs", ""),
                "profile_known": any("truth" in p for p in s.get("parameters", [])),
                "parameters": s.get("parameters", []),
                "delay_steps": s.get("delay_steps"),
                "heldout": {m: held[m]["normalised"] for m in ("nominal", "calibrated") if m in held},
                "reduction": held.get("reduction"),
                "warnings": s.get("warnings", []),
                "inertial": _inertial(s.get("inertial")),
                "overlay": c.predictions is not None,
            }
        )
    return out


def _inertial(block: dict | None) -> dict | None:
    """calibrate's ``inertial`` block as the template shows it: the identifiable combinations, each
    joint body's mass share in them, and the torque score (overall and worst joint, in %) per model."""
    if not block:
        return None
    scores = {
        model: {"overall_pct": 100 * e["overall"], "worst_pct": 100 * max(e["per_joint"].values())}
        for model, e in (block.get("torque_error_vs_truth") or {}).items()
    }
    return {
        "combinations": block["identifiable_combinations"],
        "parameters": block["parameters"],
        "mass_shares": block["mass_share_identifiable"],
        "torque": scores,
    }


def overlay(c: Calibration) -> go.Figure | None:
    """The first held-out run's first windows: measured joint positions, and each model's prediction
    from the measured state at every window's start (the breaks between windows are those restarts)."""
    table = c.predictions
    if table is None or table.empty:
        return None
    run = table["run"].iloc[0]
    table = table[(table["run"] == run) & (table["start_s"] < table["start_s"].min() + OVERLAY_SECONDS)]
    joints = [col[2:] for col in table.columns if col.startswith("q/")]
    fig = make_subplots(
        rows=len(joints), cols=1, shared_xaxes=True, subplot_titles=[f"position {html.escape(j)}" for j in joints]
    )
    for model in MODELS:
        rows = table[table["model"] == model]
        for i, joint in enumerate(joints):
            x, y = [], []
            for _, window in rows.groupby("window", sort=True):
                x += [*window["time_s"], None]  # a gap between windows: each restarts from the measurement
                y += [*window[f"q/{joint}"], None]
            fig.add_trace(
                go.Scatter(
                    x=x,
                    y=y,
                    mode="lines",
                    name=model,
                    legendgroup=model,
                    showlegend=i == 0,
                    line={"color": COLORS[model], "width": 2 if model == "measured" else 1.5},
                ),
                row=i + 1,
                col=1,
            )
    fig.update_xaxes(title_text="time (s)", row=len(joints), col=1)
    fig.update_layout(template="plotly_white", height=200 * len(joints) + 100, margin={"t": 50, "b": 50})
    return fig
