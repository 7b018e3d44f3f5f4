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
from pipeline.artifacts.evaluation import foot_contact_column, trajectory_feet
from pipeline.metrics import BREAKING_FRACTION, crossed_interval, robustness_curve, robustness_summary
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


def _group(e: Evaluation) -> str:
    if e.memory:
        return f"memory {e.memory}, DR level {e.level}"
    return f"DR level {e.level}" if e.level else e.label


def _groups(evaluations: list[Evaluation]) -> dict[str, list[Evaluation]]:
    """Curves are drawn per DR level of a sweep (seeds averaged; with a memory axis, per variant
    and level), per policy otherwise."""
    groups: dict[str, list[Evaluation]] = {}
    for e in evaluations:
        groups.setdefault(_group(e), []).append(e)
    return groups


def _rgba(color: str, alpha: float) -> str:
    r, g, b = (int(color[i : i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r}, {g}, {b}, {alpha})"


def _point_scores(evaluation: Evaluation, parameter: str, severities: list[float]) -> list[np.ndarray]:
    """Per severity of one robustness sweep: the episodes' normalised scores in episode order."""
    table = evaluation.episodes
    rows = table[table["domain"] == f"sweep-{parameter}"]
    return [
        rows[np.isclose(rows["severity"].to_numpy(float), s)].sort_values("episode")["normalised_score"].to_numpy(float)
        for s in severities
    ]


def curve_with_intervals(members: list[Evaluation], parameter: str, seed: int = 0) -> dict | None:
    """The curve drawn for a group of evaluations (one policy, or the seeds of a DR level): mean
    scores with per-point 95 % CIs and the breaking point with its CI (``breaking_point_ci`` None
    when not computed).

    One policy: its summary's curve, intervals included (computed here from its episodes for outputs
    written before the summary had them). Several seeds: each point's mean over seeds and episodes
    with the crossed-design interval (:func:`pipeline.metrics.crossed_interval`: the same episodes
    for every seed); the breaking point is that of the mean curve, without an interval, since a
    bootstrap of a grid index over a few seeds would under-cover."""
    curves = [e.summary.robustness[parameter] for e in members if parameter in e.summary.robustness]
    if not curves:
        return None
    severities = list(curves[0].severities)
    with_curve = [e for e in members if parameter in e.summary.robustness]
    if len(with_curve) == 1:
        curve = curves[0]
        if curve.ci_low is not None and curve.ci_high is not None and curve.breaking_point_ci is not None:
            return {**curve.to_dict(), "breaking_point_ci": curve.breaking_point_ci.to_dict()}
        points = _point_scores(with_curve[0], parameter, severities)
        if all(p.size for p in points):
            return robustness_curve(severities, points, np.random.default_rng(seed))
        return {**curve.to_dict(), "ci_low": None, "ci_high": None, "breaking_point_ci": None}
    means = np.mean([c.mean_scores for c in curves], axis=0)
    per_member = [_point_scores(e, parameter, severities) for e in with_curve]
    low, high = [], []
    for k in range(len(severities)):
        count = min(points[k].size for points in per_member)
        if count < 2:
            low.append(math.nan)
            high.append(math.nan)
            continue
        _, lo, hi = crossed_interval(np.stack([points[k][:count] for points in per_member]))
        low.append(float(lo))
        high.append(float(hi))
    return {
        "severities": severities,
        "mean_scores": means.tolist(),
        "ci_low": low,
        "ci_high": high,
        **robustness_summary(severities, means),
        "breaking_point_ci": None,
    }


def _band(severities, low, high, color: str, group: str, row: int, col: int, fig: go.Figure) -> None:
    finite = [i for i in range(len(severities)) if math.isfinite(low[i]) and math.isfinite(high[i])]
    if not finite:
        return
    x = [severities[i] for i in finite]
    fig.add_trace(
        go.Scatter(
            x=x + x[::-1],
            y=[high[i] for i in finite] + [low[i] for i in finite][::-1],
            fill="toself",
            fillcolor=_rgba(color, 0.18),
            line={"width": 0},
            mode="lines",
            name=f"{esc(group)} 95 % CI",
            legendgroup=esc(group),
            showlegend=False,
            hoverinfo="skip",
        ),
        row=row,
        col=col,
    )


def _breaking_interval(curve: dict, color: str, group: str, parameter: str, row: int, col: int, fig) -> None:
    """The breaking point's CI as a segment at the breaking threshold (BREAKING_FRACTION x nominal);
    an end beyond the grid is drawn to the last severity and said in the hover text."""
    ci = curve["breaking_point_ci"]
    if ci is None or ci["low"] is None:
        return
    severities = curve["severities"]
    high = ci["high"] if ci["high"] is not None else severities[-1]
    beyond = " (beyond the grid)" if ci["high"] is None else ""
    y = BREAKING_FRACTION * curve["nominal_score"]
    fig.add_trace(
        go.Scatter(
            x=[ci["low"], high],
            y=[y, y],
            mode="lines+markers",
            marker={"symbol": "line-ns", "size": 10, "color": color, "line": {"width": 2, "color": color}},
            line={"color": color, "width": 2, "dash": "dot"},
            name=f"{esc(group)} breaking point 95 % CI",
            legendgroup=esc(group),
            showlegend=False,
            hovertemplate=(
                f"{esc(group)}: breaking point of {esc(parameter)}, 95 % CI {ci['low']:g} to "
                f"{ci['high'] if ci['high'] is not None else severities[-1]:g}{beyond}; "
                f"{ci['no_break_fraction']:.0%} of resamples never break<extra></extra>"
            ),
        ),
        row=row,
        col=col,
    )


def robustness(evaluations: list[Evaluation]) -> go.Figure | None:
    """Per swept parameter, one mean-score curve per group with its per-point 95 % CI band, the
    breaking point (×) and the breaking point's 95 % CI (a dotted segment at the breaking threshold)."""
    parameters = list(dict.fromkeys(p for e in evaluations for p in e.summary.robustness))
    if not parameters:
        return None
    cols = min(4, len(parameters))
    nrows = math.ceil(len(parameters) / cols)
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=[esc(p) for p in parameters], vertical_spacing=0.12)
    for g, (group, members) in enumerate(_groups(evaluations).items()):
        for p, parameter in enumerate(parameters):
            curve = curve_with_intervals(members, parameter)
            if curve is None:
                continue
            severities, scores = list(curve["severities"]), list(curve["mean_scores"])
            row, col = p // cols + 1, p % cols + 1
            if curve["ci_low"] is not None:
                _band(severities, curve["ci_low"], curve["ci_high"], _color(g), group, row, col, fig)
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
            breaking = curve["breaking_point"]
            if breaking is not None:
                fig.add_trace(
                    go.Scatter(
                        x=[breaking],
                        # the breaking point is a grid severity (np.interp would need an increasing axis)
                        y=[scores[int(np.argmin(np.abs(np.asarray(severities, float) - breaking)))]],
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
            _breaking_interval(curve, _color(g), group, parameter, row, col, fig)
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


def _interval(estimate, digits: int, signed: bool) -> str:
    """' [low, high]' of a bootstrap CI, or '' when there is none (older outputs, too few policies)."""
    if estimate is None or not (np.isfinite(estimate.low) and np.isfinite(estimate.high)):
        return ""
    fmt = f"{{:{'+' if signed else ''}.{digits}f}}"
    return f" [{fmt.format(estimate.low)}, {fmt.format(estimate.high)}]"


def _correlation_title(target: str, c) -> str:
    if not np.isfinite(c.spearman):
        return f"{esc(target)}: SRCC n/a"
    return (  # two lines: with their intervals, both do not fit a third of the page
        f"{esc(target)}: SRCC {c.spearman:+.2f}{_interval(c.spearman_ci, 2, True)}<br>"
        f"MMRV {c.mmrv:.3f}{_interval(c.mmrv_ci, 3, False)}"
    )


def correlation(report_input: ReportInput) -> go.Figure | None:
    """Source against target score per policy of a sweep, per target, with SRCC and MMRV (and their
    95 % bootstrap CIs over policies, where the summary has them)."""
    correlations = report_input.summary.correlation
    if not correlations:
        return None
    targets = list(correlations)
    cols = min(3, len(targets))
    nrows = math.ceil(len(targets) / cols)
    titles = [_correlation_title(t, c) for t, c in correlations.items()]
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=titles, vertical_spacing=0.2)
    levels = {e.label: _group(e) for e in report_input.evaluations}  # a DR level (and memory variant)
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
    fig.update_layout(**{**LAYOUT, "margin": {**LAYOUT["margin"], "t": 70}}, height=350 * nrows + 80)
    return fig


def _error_bars(estimates: list[dict]) -> dict:
    """Plotly error bars of 95 % CIs around their values (none where a bound is NaN: one seed)."""
    plus, minus = [], []
    for e in estimates:
        finite = math.isfinite(e["ci_low"]) and math.isfinite(e["ci_high"])
        plus.append(e["ci_high"] - e["value"] if finite else None)
        minus.append(e["value"] - e["ci_low"] if finite else None)
    return {"type": "data", "symmetric": False, "array": plus, "arrayminus": minus, "thickness": 1.5}


def memory(table: dict) -> go.Figure | None:
    """One sweep's memory variants (:func:`reports.tables.memory_tables`): per target, the mean
    target score of each variant with its 95 % CI, over every DR level and, with several levels,
    at each level (one series per level)."""
    targets = {t: rows for t, rows in table["targets"].items() if rows}
    if not targets:
        return None
    cols = min(3, len(targets))
    nrows = math.ceil(len(targets) / cols)
    fig = make_subplots(rows=nrows, cols=cols, subplot_titles=[esc(t) for t in targets], vertical_spacing=0.2)
    series = ["", *table["levels"]] if len(table["levels"]) > 1 else [""]
    for k, rows in enumerate(targets.values()):
        row, col = k // cols + 1, k % cols + 1
        for s, level in enumerate(series):
            picked = [r for r in rows if r.level == level]
            if not picked:
                continue
            name = "every DR level" if level == "" else f"DR level {level}"
            fig.add_trace(
                go.Scatter(
                    x=[esc(r.memory) for r in picked],
                    y=[r.score["value"] for r in picked],
                    error_y=_error_bars([r.score for r in picked]),
                    mode="markers",
                    marker={
                        "size": 11 if level == "" else 8,
                        "color": _color(s),
                        "symbol": "diamond" if level == "" else "circle",
                    },
                    name=esc(name),
                    legendgroup=esc(name),
                    showlegend=k == 0,
                    customdata=[r.policies for r in picked],
                    hovertemplate=f"{esc(name)}<br>memory %{{x}}: target score %{{y:.3f}} (%{{customdata}} policies)<extra></extra>",
                ),
                row=row,
                col=col,
            )
    fig.update_xaxes(title_text="policy memory", type="category")
    fig.update_yaxes(title_text="target score", col=1)
    fig.update_layout(**LAYOUT, height=350 * nrows + 80, scattermode="group")
    return fig


def _curve_trace(name: str, values: list, estimates: list[dict | None], color: str, first: bool) -> go.Scatter:
    """One variant's line along one robustness parameter (values without a point left out)."""
    kept = [(v, e) for v, e in zip(values, estimates, strict=True) if e is not None]
    return go.Scatter(
        x=[v for v, _ in kept],
        y=[e["value"] for _, e in kept],
        error_y=_error_bars([e for _, e in kept]),
        mode="lines+markers",
        line={"color": color},
        name=esc(name),
        legendgroup=esc(name),
        showlegend=first,
        hovertemplate=f"{esc(name)}<br>%{{x}}: %{{y:+.3f}}<extra></extra>",
    )


def memory_curves(table: dict) -> go.Figure | None:
    """One sweep's memory variants along its robustness sweeps (``table["curves"]``:
    :func:`reports.tables.memory_curve_tables`): per parameter, a panel of each variant's proxy score
    by swept value and one of each non-reference variant's paired difference from the reference."""
    curves = table["curves"]
    if not curves:
        return None
    reference = table["reference"]
    titles = [esc(t) for c in curves for t in (f"{c['parameter']}: score", f"{c['parameter']}: − {reference}")]
    fig = make_subplots(rows=len(curves), cols=2, subplot_titles=titles, vertical_spacing=0.3 / len(curves))
    colors = {r.memory: _color(i) for i, r in enumerate(curves[0]["rows"])}
    for k, curve in enumerate(curves):
        for r in curve["rows"]:
            color = colors.setdefault(r.memory, _color(len(colors)))
            fig.add_trace(_curve_trace(r.memory, curve["swept"], r.scores, color, k == 0), row=k + 1, col=1)
            if r.differences is not None:
                trace = _curve_trace(r.memory, curve["swept"], r.differences, color, False)
                fig.add_trace(trace, row=k + 1, col=2)
        fig.add_hline(y=0, line={"color": "grey", "dash": "dot", "width": 1}, row=k + 1, col=2)
        fig.update_xaxes(title_text=esc(curve["parameter"]), row=k + 1)
    fig.update_yaxes(title_text="proxy score", col=1)
    fig.update_yaxes(title_text=f"score − {esc(reference)}", col=2)
    fig.update_layout(**LAYOUT, height=300 * len(curves) + 80)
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


def contact_intervals(time_s: np.ndarray, contact: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start, end) in s of each run of steps in contact; step k lasts from ``time_s[k] - dt`` to
    ``time_s[k]`` (a trajectory's time is that of the state the step reached)."""
    time_s, contact = np.asarray(time_s, float), np.asarray(contact, bool)
    if not contact.size:
        return np.zeros(0), np.zeros(0)
    dt = float(np.median(np.diff(time_s))) if time_s.size > 1 else float(time_s[0])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], contact.astype(np.int8), [0]])))
    on, off = edges[::2], edges[1::2]
    return time_s[on] - dt, time_s[off - 1]


def _gait_title(domain: str, contacts: np.ndarray, reference: np.ndarray | None) -> str:
    """A panel's title: the domain, its duty factor (share of foot-steps in contact) and, against the
    source, the share of foot-steps whose contact state agrees (over the steps both ran)."""
    title = f"{esc(domain)}: in contact {contacts.mean():.0%} of foot-steps"
    if reference is not None:
        n = min(len(reference), len(contacts))
        title += f", agrees with the source on {(reference[:n] == contacts[:n]).mean():.0%}" if n else ""
    return title


def gait(evaluation: Evaluation, episode: int = 0) -> go.Figure | None:
    """The contact schedule of one paired episode of a legged robot: a panel per domain, a row per foot,
    a bar wherever the foot is in contact, on one time axis (None without foot-contact columns)."""
    table = evaluation.trajectories
    feet = trajectory_feet(table) if table is not None else []
    if not feet:
        return None
    table = table[table["episode"] == episode]
    groups = list(table.groupby("domain", sort=False))
    if not groups:
        return None
    columns = [foot_contact_column(f) for f in feet]
    flags = {domain: rows.sort_values("step")[columns].to_numpy(bool) for domain, rows in groups}
    reference = flags[groups[0][0]]
    titles = [_gait_title(d, flags[d], None if d == groups[0][0] else reference) for d, _ in groups]
    fig = make_subplots(
        rows=len(groups), cols=1, shared_xaxes=True, subplot_titles=titles, vertical_spacing=0.25 / len(groups)
    )
    for d, (domain, rows) in enumerate(groups):
        time_s = rows.sort_values("step")["time_s"].to_numpy(float)
        for f, foot in enumerate(feet):
            start, end = contact_intervals(time_s, flags[domain][:, f])
            fig.add_trace(
                go.Bar(
                    base=start,
                    x=end - start,
                    y=[esc(foot)] * len(start),
                    orientation="h",
                    width=0.7,
                    marker={"color": _color(d), "line": {"width": 0}},
                    name=esc(domain),
                    legendgroup=esc(domain),
                    showlegend=f == 0,
                    hovertemplate=f"{esc(domain)} {esc(foot)}: contact %{{base:.2f}} s for %{{x:.2f}} s<extra></extra>",
                ),
                row=d + 1,
                col=1,
            )
        fig.update_yaxes(categoryorder="array", categoryarray=[esc(f) for f in feet][::-1], row=d + 1, col=1)
    fig.update_xaxes(title_text="time (s)", row=len(groups), col=1)
    fig.update_layout(**LAYOUT, height=40 * len(feet) * len(groups) + 60 * len(groups) + 80, barmode="overlay")
    return fig
