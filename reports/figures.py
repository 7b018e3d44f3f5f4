"""Plotly figures of a report. Every label that comes from a user (experiment, profile, DR level or
cell names) is HTML-escaped: plotly renders a subset of HTML in text, so a raw name could inject
markup into the page."""

from __future__ import annotations

import html
import math

import numpy as np
import plotly.colors
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from pipeline.artifacts import ACTION_PREFIX, JOINT_POSITION_PREFIX, TRAIN_LOG_EVAL_COLUMN
from pipeline.metrics import robustness_summary
from reports.inputs import Evaluation, ReportInput

PALETTE = plotly.colors.qualitative.Plotly
LAYOUT = {"template": "plotly_white", "margin": {"l": 60, "r": 20, "t": 50, "b": 50}, "font": {"size": 12}}


def esc(text) -> str:
    return html.escape(str(text), quote=True)


def _color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def gap_heatmap(rows: list[str], domains: list[str], values: np.ndarray, row_title: str) -> go.Figure:
    finite = values[np.isfinite(values)]
    zmax = max(0.25, float(finite.max())) if finite.size else 1.0
    fig = go.Figure(
        go.Heatmap(
            z=values,
            x=[esc(d) for d in domains],
            y=[esc(r) for r in rows],
            zmin=min(0.0, float(finite.min())) if finite.size else 0.0,
            zmax=zmax,
            colorscale="RdYlGn_r",
            texttemplate="%{z:+.3f}",
            hovertemplate="%{y} → %{x}: gap %{z:+.4f}<extra></extra>",
            colorbar={"title": {"text": "gap"}},
        )
    )
    fig.update_layout(
        **LAYOUT,
        height=max(220, 60 * len(rows) + 140),
        xaxis_title="target domain",
        yaxis_title=row_title,
        yaxis_autorange="reversed",
    )
    return fig


def _groups(evaluations: list[Evaluation]) -> dict[str, list[Evaluation]]:
    """Curves are drawn per DR level of a sweep (seeds averaged), per policy otherwise."""
    groups: dict[str, list[Evaluation]] = {}
    for e in evaluations:
        groups.setdefault(f"DR level {e.level}" if e.level else e.label, []).append(e)
    return groups


def robustness(evaluations: list[Evaluation]) -> go.Figure | None:
    parameters = list(dict.fromkeys(p for e in evaluations for p in e.summary.robustness))
    if not parameters:
        return None
    cols = min(4, len(parameters))
    nrows = math.ceil(len(parameters) / cols)
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=[esc(p) for p in parameters], vertical_spacing=0.12)
    for g, (group, members) in enumerate(_groups(evaluations).items()):
        for p, parameter in enumerate(parameters):
            curves = [e.summary.robustness[parameter] for e in members if parameter in e.summary.robustness]
            if not curves:
                continue
            severities = list(curves[0].severities)
            scores = np.mean([c.mean_scores for c in curves], axis=0)
            row, col = p // cols + 1, p % cols + 1
            fig.add_trace(
                go.Scatter(
                    x=severities,
                    y=scores,
                    mode="lines+markers",
                    name=esc(group),
                    legendgroup=esc(group),
                    showlegend=p == 0,
                    line={"color": _color(g)},
                    hovertemplate=f"{esc(group)}<br>{esc(parameter)}=%{{x}}: score %{{y:.3f}}<extra></extra>",
                ),
                row=row,
                col=col,
            )
            breaking = robustness_summary(severities, scores)["breaking_point"]
            if breaking is not None:
                fig.add_trace(
                    go.Scatter(
                        x=[breaking],
                        y=[float(np.interp(breaking, severities, scores))],
                        mode="markers",
                        marker={"symbol": "x", "size": 12, "color": _color(g), "line": {"width": 2}},
                        name=f"{esc(group)} breaking point",
                        legendgroup=esc(group),
                        showlegend=False,
                        hovertemplate=f"{esc(group)}: breaks at {esc(parameter)}=%{{x}}<extra></extra>",
                    ),
                    row=row,
                    col=col,
                )
    fig.update_yaxes(title_text="score", col=1)
    fig.update_layout(**LAYOUT, height=280 * nrows + 80)
    return fig


def training(evaluations: list[Evaluation]) -> go.Figure | None:
    logs = [(e, e.train_log) for e in evaluations if e.train_log is not None]
    if not logs:
        return None
    fig = make_subplots(rows=1, cols=2, subplot_titles=("mean episode return", "evaluation success rate"))
    for i, (e, log) in enumerate(logs):
        name = esc(e.label)
        fig.add_trace(
            go.Scatter(
                x=log["iteration"],
                y=log["mean_episode_return"],
                mode="lines",
                name=name,
                legendgroup=name,
                line={"color": _color(i)},
            ),
            row=1,
            col=1,
        )
        evaluated = log.dropna(subset=[TRAIN_LOG_EVAL_COLUMN]) if TRAIN_LOG_EVAL_COLUMN in log else log.iloc[0:0]
        y = evaluated[TRAIN_LOG_EVAL_COLUMN] if len(evaluated) else log["episode_success_rate"]
        x = evaluated["iteration"] if len(evaluated) else log["iteration"]
        fig.add_trace(
            go.Scatter(
                x=x, y=y, mode="lines+markers", name=name, legendgroup=name, showlegend=False, line={"color": _color(i)}
            ),
            row=1,
            col=2,
        )
    fig.update_xaxes(title_text="PPO iteration")
    fig.update_yaxes(range=[0, 1.02], row=1, col=2)
    fig.update_layout(**LAYOUT, height=380)
    return fig


def correlation(report_input: ReportInput) -> go.Figure | None:
    """Source against target score per policy of a sweep, per target, with SRCC and MMRV."""
    correlations = report_input.summary.correlation
    if not correlations:
        return None
    targets = list(correlations)
    cols = min(3, len(targets))
    nrows = math.ceil(len(targets) / cols)
    titles = [
        f"{esc(t)}: SRCC {c.spearman:+.2f}, MMRV {c.mmrv:.3f}" if np.isfinite(c.spearman) else f"{esc(t)}: SRCC n/a"
        for t, c in correlations.items()
    ]
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=titles, vertical_spacing=0.15)
    levels = {e.label: e.level for e in report_input.evaluations}
    level_color = {level: _color(i) for i, level in enumerate(dict.fromkeys(levels.values()))}
    for k, c in enumerate(correlations.values()):
        policies = list(c.source_scores)
        x = [c.source_scores[p] for p in policies]
        y = [c.target_scores[p] for p in policies]
        low, high = min(x + y), max(x + y)
        row, col = k // cols + 1, k % cols + 1
        fig.add_trace(
            go.Scatter(
                x=[low, high],
                y=[low, high],
                mode="lines",
                line={"dash": "dot", "color": "#999"},
                showlegend=False,
                hoverinfo="skip",
            ),
            row=row,
            col=col,
        )
        fig.add_trace(
            go.Scatter(
                x=x,
                y=y,
                mode="markers",
                marker={"size": 10, "color": [level_color.get(levels.get(p), "#333") for p in policies]},
                text=[esc(p) for p in policies],
                hovertemplate="%{text}<br>source %{x:.3f}, target %{y:.3f}<extra></extra>",
                showlegend=False,
            ),
            row=row,
            col=col,
        )
    fig.update_xaxes(title_text="source score")
    fig.update_yaxes(title_text="target score", col=1)
    fig.update_layout(**LAYOUT, height=330 * nrows + 60)
    return fig


def trajectories(evaluation: Evaluation, episode: int = 0) -> go.Figure | None:
    table = evaluation.trajectories
    if table is None or table.empty:
        return None
    table = table[table["episode"] == episode]
    positions = [c for c in table.columns if c.startswith(JOINT_POSITION_PREFIX)]
    series = positions + [c for c in table.columns if c.startswith(ACTION_PREFIX)]
    titles = [
        f"position {esc(c[len(JOINT_POSITION_PREFIX) :])}"
        if c in positions
        else f"action {esc(c[len(ACTION_PREFIX) :])}"
        for c in series
    ]
    fig = make_subplots(rows=len(series), cols=1, shared_xaxes=True, subplot_titles=titles, vertical_spacing=0.04)
    for d, (domain, rows) in enumerate(table.groupby("domain", sort=False)):
        for s, column in enumerate(series):
            fig.add_trace(
                go.Scatter(
                    x=rows["time_s"],
                    y=rows[column],
                    mode="lines",
                    name=esc(domain),
                    legendgroup=esc(domain),
                    showlegend=s == 0,
                    line={"color": _color(d), "width": 1.5},
                ),
                row=s + 1,
                col=1,
            )
    fig.update_xaxes(title_text="time (s)", row=len(series), col=1)
    fig.update_layout(**LAYOUT, height=170 * len(series) + 100)
    return fig
