"""The sweep's analysis: per level and target the gap with crossed CIs over seeds and episodes,
per target the DR level to train with (the best target score, paired against the runner-up), the
sim-to-target correlations over the sweep's policies, and the memory variants' comparison.

Pure functions of the sweep's episode table (``OUT/episodes.parquet``'s rows), its cells and their
records; the sweep stage (``pipeline.stages.sweep``) runs the cells and calls :func:`analyse`.
A cell trained with ``[train] stop_at_threshold`` whose source never reached the threshold is
left out of every comparison between levels: its small gap would mean "nothing to lose", not
"transfers".
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from pipeline import metrics
from pipeline.artifacts import SOURCE_DOMAIN, CellRecord
from pipeline.artifacts.sweep import SWEEP_MEMORY_COLUMN
from randomization.profiles import ROBUSTNESS_GRID

if TYPE_CHECKING:
    from pipeline.stages.sweep import Cell


def _crossed_scores(rows: pd.DataFrame, domain: str, index: str | list[str] = "seed") -> pd.DataFrame:
    """One domain's normalised scores as a (policy, episode) table: a row per policy (a seed, or
    the ``index`` columns that name one), a column per episode index (the same start for every
    policy: every cell is evaluated with the same seed)."""
    picked = rows[rows["domain"] == domain]
    return picked.pivot_table(index=index, columns="episode", values="normalised_score", aggfunc="mean")


def _aligned(*tables: pd.DataFrame) -> tuple[list[pd.DataFrame], int, int]:
    """The (policy, episode) tables cut to the policies every table has and the episodes every one
    of those policies has in every table; with the counts of both."""
    policies = tables[0].index
    for table in tables[1:]:
        policies = policies.intersection(table.index)
    tables = tuple(table.loc[policies] for table in tables)
    episodes = tables[0].columns[tables[0].notna().all()]
    for table in tables[1:]:
        episodes = episodes.intersection(table.columns[table.notna().all()])
    return [table[episodes] for table in tables], len(policies), len(episodes)


def _level_gap(rows: pd.DataFrame, target: str, index: str | list[str] = "seed") -> dict | None:
    """The gap of one level to one target over its seeds (its policies: ``index``) and the episodes
    every seed has in both domains, with the crossed-design CI (:func:`pipeline.metrics.crossed_gap`)."""
    (source, tgt), seeds, episodes = _aligned(
        _crossed_scores(rows, SOURCE_DOMAIN, index), _crossed_scores(rows, target, index)
    )
    if not seeds or not episodes:
        return None
    success = rows[rows["domain"] == target]["success"]
    return {
        "gap": metrics.crossed_gap(source.to_numpy(), tgt.to_numpy()).as_dict(),
        "seeds": seeds,
        "target_success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
        "episodes": episodes,
    }


MEMORY_POLICY = ["level", "seed"]
"""What names one policy of a memory variant: its cell's DR level and seed (the pairing key)."""


def memory_reference(variants: list[str]) -> str:
    """The variant the others are compared with: "none" when the sweep has it, else the first."""
    return "none" if "none" in variants else variants[0]


def _memory_gap(
    rows: pd.DataFrame, reference: pd.DataFrame | None, versus: str, target: str, source_domain: str = SOURCE_DOMAIN
) -> dict | None:
    """One memory variant (``rows``: its cells' episodes, at one level or at all of them) in one
    target: its score and gap over its policies and episodes (crossed CIs), and, given the rows of
    the reference variant ``versus``, the differences paired by (level, seed) and episode. The gap
    is taken from ``source_domain`` (a robustness curve's nominal point: :func:`_memory_curves`)."""
    scores = [_crossed_scores(rows, domain, MEMORY_POLICY) for domain in (source_domain, target)]
    (source, tgt), policies, episodes = _aligned(*scores)
    if not policies or not episodes:
        return None
    s, t = source.to_numpy(), tgt.to_numpy()
    success = rows[rows["domain"] == target]["success"]
    out = {
        "score": metrics.crossed_mean(t).as_dict(),
        "gap": metrics.crossed_gap(s, t).as_dict(),
        "policies": policies,
        "episodes": episodes,
        "target_success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
    }
    if reference is None:
        return out
    theirs = [_crossed_scores(reference, domain, MEMORY_POLICY) for domain in (source_domain, target)]
    (s, t, s_ref, t_ref), pairs, paired_episodes = _aligned(*scores, *theirs)
    if not pairs or not paired_episodes:
        return out
    s, t, s_ref, t_ref = (table.to_numpy() for table in (s, t, s_ref, t_ref))
    return {
        **out,
        "versus": versus,
        "score_difference": metrics.crossed_mean(t - t_ref).as_dict(),
        "gap_difference": metrics.crossed_gap(s - t, s_ref - t_ref).as_dict(),
        "paired_policies": pairs,
        "paired_episodes": paired_episodes,
    }


def _memory_gaps(rows: pd.DataFrame, reference: pd.DataFrame | None, versus: str, targets: list[str]) -> dict:
    gaps = {target: _memory_gap(rows, reference, versus, target) for target in targets}
    return {target: gap for target, gap in gaps.items() if gap is not None}


MEMORY_CURVES_FIRST = ("latency_steps", "motor_time_constant_s")
"""The robustness parameters a memory comparison lists first: the loop-timing terms (issue 18's
question: a delay or a lag is what one observation cannot show a memoryless policy). Every other
parameter the cells were swept along follows, in ``ROBUSTNESS_GRID`` order: a history may as well
identify a mass or a friction, and a list of the others could only fall behind the grid."""
NOMINAL_POINT, SWEPT_POINT = "nominal-point", "swept-point"
"""The two domains one robustness point is compared in (:func:`_curve_point`): the two rows of one
parameter's curve both live in its ``sweep-<parameter>`` domain, told apart by severity."""


def curve_parameters(points: pd.DataFrame) -> list[str]:
    """The robustness parameters of ``points`` (robustness-sweep rows), in memory-comparison order
    (:data:`MEMORY_CURVES_FIRST`, then the grid's); parameters the grid does not know are skipped,
    as the evaluation's own curves skip them (``pipeline.stages.evaluate._robustness``)."""
    present = set(points["parameter"])
    order = [*MEMORY_CURVES_FIRST, *(p for p in ROBUSTNESS_GRID if p not in MEMORY_CURVES_FIRST)]
    return [p for p in order if p in present]


def _curve_point(rows: pd.DataFrame, nominal: float, severity: float) -> pd.DataFrame:
    """One parameter's rows (``rows``) at its nominal point (as :data:`NOMINAL_POINT`) and at
    ``severity`` (as :data:`SWEPT_POINT`): every point of a curve runs the same paired episodes, so
    episode e of one is episode e of the other (a sweep point's episodes are not the source's:
    fewer, from another batch)."""
    at = rows["severity"]
    return pd.concat(
        [rows[at == nominal].assign(domain=NOMINAL_POINT), rows[at == severity].assign(domain=SWEPT_POINT)]
    )


def _memory_curves(points: pd.DataFrame, reference: pd.DataFrame | None, versus: str, parameters: list[str]) -> dict:
    """Per robustness parameter, the swept values with a point and per value the variant's
    comparison there (:func:`_memory_gap`: score at the point, gap from the curve's nominal point,
    and the differences from ``versus`` paired by (level, seed) and episode)."""
    out = {}
    for parameter in parameters:
        grid = ROBUSTNESS_GRID[parameter]  # the nominal value first
        mine = points[points["parameter"] == parameter]
        theirs = None if reference is None else reference[reference["parameter"] == parameter]
        severities, compared = [], []
        for severity in grid:
            ref = None if theirs is None else _curve_point(theirs, grid[0], severity)
            point = _memory_gap(_curve_point(mine, grid[0], severity), ref, versus, SWEPT_POINT, NOMINAL_POINT)
            if point is not None:
                severities.append(severity)
                compared.append(point)
        if compared:
            out[parameter] = {"severities": severities, "points": compared}
    return out


def _memory(
    table: pd.DataFrame,
    cells: list[Cell],
    targets: list[str],
    records: dict[str, CellRecord],
    points: pd.DataFrame | None = None,
) -> dict:
    """Per memory variant (in grid order): per target over every level, per level and target, the
    variant's training time per iteration, and, given robustness-sweep rows (``points``), its
    comparison along each swept parameter (``curves``: :func:`_memory_curves`, over every level)."""
    variants = list(dict.fromkeys(c.memory for c in cells))
    reference = memory_reference(variants)
    levels = list(dict.fromkeys(str(c.level) for c in cells))
    by_variant = {v: table[table[SWEEP_MEMORY_COLUMN] == v] for v in variants}
    out = {}
    for variant in variants:
        rows = by_variant[variant]
        theirs = None if variant == reference else by_variant[reference]
        per_level = {}
        for level in levels:
            mine = rows[rows["level"] == level]
            ref = None if theirs is None else theirs[theirs["level"] == level]
            per_level[level] = _memory_gaps(mine, ref, reference, targets)
        trained = [
            r.train
            for c in cells
            if c.memory == variant and (r := records.get(c.name)) is not None and r.ok and r.train
        ]
        per_iteration = [t.train_wall_time_s / t.iterations for t in trained if t.iterations]
        out[variant] = {
            "targets": _memory_gaps(rows, theirs, reference, targets),
            "levels": per_level,
            "cells": len(trained),
            "train_s_per_iteration": float(np.mean(per_iteration)) if per_iteration else None,
        }
    if points is not None and not points.empty:  # without: the summary of before, key for key
        parameters = curve_parameters(points)
        by_variant = {v: points[points[SWEEP_MEMORY_COLUMN] == v] for v in variants}
        for variant in variants:
            theirs = None if variant == reference else by_variant[reference]
            out[variant]["curves"] = _memory_curves(by_variant[variant], theirs, reference, parameters)
    return {"memory_reference": reference, "memory": out}


def unconverged_cells(records: list[CellRecord]) -> list[str]:
    """The finished cells whose training was asked to converge (``[train] stop_at_threshold``) and
    ran out of budget first; a cell trained without the option is never one."""
    return [r.cell for r in records if r.ok and r.train is not None and r.train.converged is False]


def _level_score(rows: pd.DataFrame, target: str, index: str | list[str]) -> dict | None:
    """One level's absolute target score over its policies and the episodes all of them have
    (crossed CI), and its success over every target episode (Wilson)."""
    [scores], policies, episodes = _aligned(_crossed_scores(rows, target, index))
    if not policies or not episodes:
        return None
    success = rows[rows["domain"] == target]["success"]
    return {
        "score": metrics.crossed_mean(scores.to_numpy()).as_dict(),
        "success": metrics.wilson_interval(int(success.sum()), len(success)).as_dict(),
        "policies": policies,
        "episodes": episodes,
    }


def _answer(table: pd.DataFrame, levels: list[str], target: str, index: str | list[str]) -> dict:
    """The level with the best target score and its difference from the runner-up's, paired by
    policy (seed, or memory variant and seed) and episode, with the crossed CI of the differences."""
    scored = {level: _level_score(table[table["level"] == level], target, index) for level in levels}
    scored = {level: s for level, s in scored.items() if s is not None}
    ranked = sorted(scored, key=lambda level: -scored[level]["score"]["value"])  # stable: grid order on ties
    best, runner_up = (ranked + [None, None])[:2]
    out = {"levels": scored, "recommended": best, "runner_up": runner_up, "difference": None}
    out |= {"paired_policies": 0, "paired_episodes": 0, "better": False}
    if runner_up is None:
        return out
    if NO_DR in scored:
        versus = {level: _paired(table, level, NO_DR, target, index) for level in scored if level != NO_DR}
        out["versus_none"] = {level: v[0].as_dict() for level, v in versus.items() if v is not None}
    paired = _paired(table, best, runner_up, target, index)
    if paired is None:
        return out
    difference, pairs, episodes = paired
    # NaN bounds (one paired seed) compare false: no interval, no claim
    return out | {
        "difference": difference.as_dict(),
        "paired_policies": pairs,
        "paired_episodes": episodes,
        "better": bool(difference.low > 0),
    }


NO_DR = "none"
"""The level without randomisation, which every other level is also compared with (``versus_none``)."""


def _paired(table: pd.DataFrame, level: str, other: str, target: str, index: str | list[str]):
    """``level``'s target score minus ``other``'s, paired by policy and episode: (crossed interval,
    pairs, episodes), or None without a pair."""
    mine, theirs = (_crossed_scores(table[table["level"] == name], target, index) for name in (level, other))
    (mine, theirs), pairs, episodes = _aligned(mine, theirs)
    if not pairs or not episodes:
        return None
    return metrics.crossed_mean(mine.to_numpy() - theirs.to_numpy()), pairs, episodes


CORRELATIONS = {"pearson": metrics.pearson, "spearman": metrics.spearman, "mmrv": metrics.mmrv}
"""The sim-to-target statistics of a sweep, in the order of its summary's correlation record."""


def _correlation(policies: pd.DataFrame, target: str, rng: np.random.Generator) -> dict:
    """Source against target mean score over the policies that have both, with bootstrap CIs over
    policies for SRCC, Pearson and MMRV."""
    both = policies[[SOURCE_DOMAIN, target]].dropna()
    s, t = both[SOURCE_DOMAIN].to_numpy(), both[target].to_numpy()
    intervals = {name: metrics.policy_bootstrap(s, t, f, rng) for name, f in CORRELATIONS.items()}
    return {
        "policies": len(s),
        **{name: est.value for name, est in intervals.items()},
        "source_scores": dict(zip(both.index, s.tolist(), strict=True)),
        "target_scores": dict(zip(both.index, t.tolist(), strict=True)),
        **{f"{name}_ci": est.as_dict() for name, est in intervals.items()},
    }


def analyse(table: pd.DataFrame, cells: list[Cell], seed: int = 0, records: list[CellRecord] | None = None) -> dict:
    """Per level and target: the gap with a CI across seeds and episodes (crossed: the same episodes
    for every seed); per target: the answer (:func:`_answer`: target score and success by level,
    the recommended level and its paired comparison with the runner-up) and how well source scores
    rank the sweep's policies as the target does (SRCC, Pearson, MMRV, each with a bootstrap CI
    over policies).

    ``records`` (the cells' records) name the unconverged cells (:func:`unconverged_cells`): listed
    in ``unconverged`` and left out of the gaps, the answer and the memory comparison; the
    correlations keep every policy. With a memory axis (cells with a ``memory``; ``table`` with a
    ``memory`` column): a level's gap and score are over every variant's policies at it, and
    ``memory`` compares the variants (see :func:`_memory`; the records give their training times)."""
    rng = np.random.default_rng(seed)
    points = None
    if "parameter" in table:  # robustness-sweep points have their own curves, not gaps
        points, table = table[table["parameter"] != ""], table[table["parameter"] == ""]
    has_memory = any(c.memory is not None for c in cells)
    index = [SWEEP_MEMORY_COLUMN, "seed"] if has_memory else "seed"
    targets = [d for d in table["domain"].unique() if d != SOURCE_DOMAIN]
    unconverged = unconverged_cells(records or [])
    compared = table[~table["cell"].isin(unconverged)]
    levels = list(dict.fromkeys(str(c.level) for c in cells))
    per_level = {}
    for level in levels:
        rows = compared[compared["level"] == level]
        gaps = {target: _level_gap(rows, target, index) for target in targets}
        per_level[level] = {target: gap for target, gap in gaps.items() if gap is not None}
    policies = table.groupby(["cell", "domain"])["normalised_score"].mean().unstack()
    out = {
        "levels": per_level,
        "correlation": {target: _correlation(policies, target, rng) for target in targets},
        "answer": {target: _answer(compared, levels, target, index) for target in targets},
        "unconverged": unconverged,
    }
    if has_memory:
        converged = None if points is None else points[~points["cell"].isin(unconverged)]
        out |= _memory(compared, cells, targets, {r.cell: r for r in records or ()}, converged)
    return out
