"""An answer per target (issue 15, item 3): target score and success by DR level with CIs, the
recommended level (the best target score) with a paired comparison against the runner-up, or "no
level is better"; the verdict "inconclusive" for a gap whose CI straddles the transfers threshold;
the sweep report shows the answer first."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts import CellRecord, SweepSummary, write_sweep_aggregate
from pipeline.stages.sweep import Cell
from pipeline.stages.sweep_analysis import analyse
from reports.build import report
from reports.tables import VERDICT_RULE, verdict
from tests.support import cell_episodes

TARGET = "proxy-moderate"
LEVELS = ("none", "low", "medium")
SEEDS = (1, 2, 3)
EPISODES = 30
T_975 = {2: 4.302652729911275, 29: 2.045229642132703, 28: 2.048407141795244}
"""Student t quantiles at 0.975 (from tables), for the intervals computed here by hand."""
Z_975 = 1.959963984540054


def _table(rng, effect: dict[str, float], episode_spread: float = 0.4) -> pd.DataFrame:
    """A sweep's episodes: every cell on the same episodes (a start effect shared by every cell,
    ``episode_spread`` wide), a level effect in the target, a per-cell offset and per-episode noise;
    rows shuffled, so that only the (seed, episode) keys can pair them."""
    start = rng.uniform(-episode_spread, episode_spread, EPISODES)
    frames = []
    for level in effect:
        for seed in SEEDS:
            offset = rng.normal(0, 0.01)
            for domain, scores in (
                ("mujoco", 0.9 + start / 3 + rng.normal(0, 0.01, EPISODES)),
                (TARGET, 0.4 + effect[level] + start + offset + rng.normal(0, 0.03, EPISODES)),
            ):
                frames.append(cell_episodes(domain, scores, f"{level}-seed{seed}", level, seed, success_above=0.45))
    table = pd.concat(frames, ignore_index=True)
    return table.sample(frac=1.0, random_state=0).reset_index(drop=True)


def _by_hand(table: pd.DataFrame, level: str) -> dict[tuple[int, int], float]:
    rows = table[(table["level"] == level) & (table["domain"] == TARGET)]
    return {(int(r.seed), int(r.episode)): float(r.normalised_score) for r in rows.itertuples()}


def _crossed_by_hand(x: np.ndarray) -> tuple[float, float, float]:
    """Two-way random-effects t interval of the grand mean of a (seeds, episodes) array."""
    p, e = x.shape
    mean = x.mean()
    ms_p = e * ((x.mean(axis=1) - mean) ** 2).sum() / (p - 1)
    ms_e = p * ((x.mean(axis=0) - mean) ** 2).sum() / (e - 1)
    half = math.sqrt((T_975[p - 1] ** 2 * ms_p + T_975[e - 1] ** 2 * ms_e) / (p * e))
    return mean, mean - half, mean + half


def _wilson_by_hand(k: int, n: int) -> tuple[float, float, float]:
    p, z = k / n, Z_975
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return p, max(0.0, centre - half), min(1.0, centre + half)


def _cells():
    return [Cell(level, seed) for level in LEVELS for seed in SEEDS]


def test_the_best_level_is_recommended_with_a_ci_paired_by_seed_and_episode():
    """medium scores 0.10 above low, low 0.15 above none; the shared start effect (±0.4) dwarfs the
    difference unpaired, so only pairing by (seed, episode) gives an interval clear of 0."""
    table = _table(np.random.default_rng(7), {"none": 0.0, "low": 0.15, "medium": 0.25})
    answer = analyse(table, _cells())["answer"][TARGET]
    scores = {level: _by_hand(table, level) for level in LEVELS}
    means = {level: np.mean(list(s.values())) for level, s in scores.items()}
    best, runner_up = sorted(means, key=means.get, reverse=True)[:2]
    assert (answer["recommended"], answer["runner_up"]) == (best, runner_up) == ("medium", "low")
    for level in LEVELS:
        grid = np.array([[scores[level][(s, e)] for e in range(EPISODES)] for s in SEEDS])
        assert tuple(answer["levels"][level]["score"].values()) == pytest.approx(_crossed_by_hand(grid))
        success = table[(table["level"] == level) & (table["domain"] == TARGET)]["success"]
        assert tuple(answer["levels"][level]["success"].values()) == pytest.approx(
            _wilson_by_hand(int(success.sum()), len(success))
        )
        assert answer["levels"][level]["policies"] == 3 and answer["levels"][level]["episodes"] == EPISODES
    pairs = np.array([[scores[best][(s, e)] - scores[runner_up][(s, e)] for e in range(EPISODES)] for s in SEEDS])
    expected = _crossed_by_hand(pairs)
    assert tuple(answer["difference"].values()) == pytest.approx(expected)
    assert answer["better"] is True and expected[1] > 0
    assert answer["paired_policies"] == 3 and answer["paired_episodes"] == EPISODES
    # Unpaired, the two levels' intervals overlap: the shared episodes carry the comparison.
    assert answer["levels"]["medium"]["score"]["ci_low"] < answer["levels"]["low"]["score"]["ci_high"]
    summary = SweepSummary.from_dict({"experiment": "x", "cells": [], **analyse(table, _cells())})
    d = answer["difference"]
    assert summary.answer[TARGET].sentence(TARGET) == (
        f"medium beats low by {d['value']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}] in {TARGET}"
    )


def test_every_level_is_compared_with_no_randomisation():
    """Does randomising pay (Peng et al., 2018)? Each level minus none, paired by seed and episode as
    the runner-up comparison, by hand; absent from a sweep without a none level."""
    table = _table(np.random.default_rng(7), {"none": 0.0, "low": 0.15, "medium": 0.25})
    answer = analyse(table, _cells())["answer"][TARGET]
    assert list(answer["versus_none"]) == ["low", "medium"]
    for level, effect in (("low", 0.15), ("medium", 0.25)):
        scores = {name: _by_hand(table, name) for name in ("none", level)}
        pairs = np.array([[scores[level][(s, e)] - scores["none"][(s, e)] for e in range(EPISODES)] for s in SEEDS])
        assert tuple(answer["versus_none"][level].values()) == pytest.approx(_crossed_by_hand(pairs))
        assert answer["versus_none"][level]["ci_low"] > effect - 0.05
    summary = SweepSummary.from_dict({"experiment": "x", "cells": [], **analyse(table, _cells())})
    assert summary.answer[TARGET].versus_none["medium"].value == pytest.approx(answer["versus_none"]["medium"]["value"])
    cells = [Cell(level, seed) for level in ("low", "medium") for seed in SEEDS]
    without = analyse(_table(np.random.default_rng(7), {"low": 0.15, "medium": 0.25}), cells)
    assert "versus_none" not in without["answer"][TARGET]


def test_no_level_is_better_when_the_paired_interval_covers_zero():
    """Two levels with the same effect: the best of them is still named, but the paired interval
    covers 0, so the answer is "no level is better"."""
    table = _table(np.random.default_rng(11), {"low": 0.1, "medium": 0.1})
    cells = [Cell(level, seed) for level in ("low", "medium") for seed in SEEDS]
    out = analyse(table, cells)
    answer = out["answer"][TARGET]
    d = answer["difference"]
    assert d["ci_low"] < 0 < d["ci_high"] and answer["better"] is False
    sentence = SweepSummary.from_dict({"experiment": "x", "cells": [], **out}).answer[TARGET].sentence(TARGET)
    assert sentence.startswith(f"no level is better in {TARGET}: {answer['recommended']} - {answer['runner_up']}")
    assert "the interval covers 0" in sentence


def test_one_paired_seed_gives_no_interval_and_no_claim():
    """Only seed 1 finished at both levels: a paired difference without an interval is no evidence,
    however large."""
    table = _table(np.random.default_rng(2), {"low": 0.0, "medium": 0.3})
    table = table[~table["cell"].isin(["low-seed2", "low-seed3"])]
    out = analyse(table, [Cell(level, seed) for level in ("low", "medium") for seed in SEEDS])
    answer = out["answer"][TARGET]
    assert answer["recommended"] == "medium" and answer["paired_policies"] == 1 and answer["better"] is False
    assert answer["difference"]["value"] > 0.2 and math.isnan(answer["difference"]["ci_low"])
    sentence = SweepSummary.from_dict({"experiment": "x", "cells": [], **out}).answer[TARGET].sentence(TARGET)
    d = answer["difference"]["value"]
    assert sentence == (
        f"no level is better in {TARGET}: medium - low {d:+.3f} (no interval: one paired seed; "
        f"1 cell pair(s) x {EPISODES} episodes)"
    )


def test_a_pairing_uses_only_the_seeds_and_episodes_both_levels_have():
    """low-seed3 failed (no rows) and one of medium's episodes is missing: the comparison is over
    seeds 1-2 and the 29 episodes every one of those cells has."""
    table = _table(np.random.default_rng(5), {"low": 0.0, "medium": 0.2})
    table = table[table["cell"] != "low-seed3"]
    table = table.drop(table[(table["cell"] == "medium-seed1") & (table["episode"] == 4)].index)
    answer = analyse(table, [Cell(level, seed) for level in ("low", "medium") for seed in SEEDS])["answer"][TARGET]
    mine, theirs = _by_hand(table, "medium"), _by_hand(table, "low")
    kept = [e for e in range(EPISODES) if e != 4]
    pairs = np.array([[mine[(s, e)] - theirs[(s, e)] for e in kept] for s in (1, 2)])
    assert answer["paired_policies"] == 2 and answer["paired_episodes"] == 29
    # 2 seeds: t with 1 degree of freedom (12.706), 28 for the episodes
    mean = pairs.mean()
    ms_p = len(kept) * ((pairs.mean(axis=1) - mean) ** 2).sum()
    ms_e = 2 * ((pairs.mean(axis=0) - mean) ** 2).sum() / (len(kept) - 1)
    half = math.sqrt((12.706204736174707**2 * ms_p + T_975[28] ** 2 * ms_e) / (2 * len(kept)))
    assert tuple(answer["difference"].values()) == pytest.approx((mean, mean - half, mean + half))


@pytest.mark.parametrize(
    ("gap", "expected"),
    [
        ((-0.0, -0.079, 0.075), "inconclusive"),  # the "degrades" that was no evidence either way
        ((0.26, 0.01, 0.51), "inconclusive"),  # straddles both thresholds: HEAD said "fails to transfer"
        ((0.01, -0.01, 0.03), "transfers"),
        ((0.1, 0.05, 0.15), "degrades"),
        ((0.3, 0.2, 0.4), "fails to transfer"),
        ((0.3, math.nan, math.nan), "fails to transfer"),
        ((0.01, math.nan, math.nan), "unknown"),
    ],
)
def test_a_gap_whose_interval_straddles_the_transfers_threshold_is_inconclusive(gap, expected):
    assert verdict(dict(zip(("value", "ci_low", "ci_high"), gap, strict=True))) == expected


def test_the_verdict_rule_names_inconclusive():
    assert "inconclusive: the CI straddles 0.05" in VERDICT_RULE


def _sweep_folder(out: Path, evaluations: list[Path], policy_dir: Path, unconverged: str) -> Path:
    """A sweep folder of real cell folders (none and low x seeds 1-2; the first evaluation for seed
    1, the second for seed 2), whose table gives low +0.3 in every target; ``unconverged`` recorded
    as a cell whose training ran out of budget."""
    import json

    train = json.loads((policy_dir / "summary.json").read_text())
    train.pop("schema_version", None)
    frames, records = [], []
    for level in ("none", "low"):
        for seed, eval_dir in zip((1, 2), evaluations, strict=True):
            cell = Cell(level, seed)
            shutil.copytree(eval_dir, out / "cells" / cell.name / "eval")
            shutil.copytree(policy_dir, out / "cells" / cell.name / "policy")
            episodes = pd.read_parquet(eval_dir / "episodes.parquet")
            episodes = episodes[episodes["parameter"] == ""].copy()
            if level == "low":
                targets = episodes["domain"] != "mujoco"
                episodes.loc[targets, "normalised_score"] += 0.3
            frames.append(episodes.assign(cell=cell.name, level=level, train_seed=seed))
            converged = cell.name != unconverged
            records.append(
                {
                    "cell": cell.name,
                    "level": level,
                    "seed": seed,
                    "status": "ok",
                    "train": {**train, "converged": converged, "iteration_budget": 2},
                }
            )
    table = pd.concat(frames, ignore_index=True).drop(columns="seed").rename(columns={"train_seed": "seed"})
    cells = [Cell(r["level"], r["seed"]) for r in records]
    analysis = analyse(table, cells, records=[CellRecord.from_dict(r) for r in records])
    summary = SweepSummary.from_dict({"experiment": "answer-sweep", "cells": records, **analysis})
    write_sweep_aggregate(out, summary, table)
    return out


def test_the_sweep_report_shows_the_answer_first_and_flags_the_unconverged_cell(
    evaluated, policy_dir, tmp_path_factory
):
    from pipeline.stages.evaluate import evaluate

    second = tmp_path_factory.mktemp("answer-eval") / "run"
    evaluate(policy_dir, second, episodes=6, seed=0, sweep_episodes=2, progress=False, workers=1, sweeps=False)
    root = tmp_path_factory.mktemp("answer")
    sweep_dir = _sweep_folder(root / "sweep", [evaluated[0], second], policy_dir, unconverged="none-seed2")
    html = report([sweep_dir], root / "report", baselines_dir=None, recording=False).read_text()
    summary = SweepSummary.from_dict(json.loads((sweep_dir / "summary.json").read_text()))
    assert summary.unconverged == ("none-seed2",)
    assert html.index('<section id="answer">') < html.index('<section id="headline">') < html.index('id="gaps"')
    section = html[html.index('<section id="answer">') : html.index('<section id="headline">')]
    assert summary.answer
    for target, answer in summary.answer.items():
        assert answer.recommended == "low" and answer.levels["none"].policies == 1  # the unconverged cell is out
        row = re.search(rf'<tr data-target="{re.escape(target)}"[^>]*>(.*?)</tr>', section, re.S)
        assert row, target
        assert answer.sentence(target) in row.group(1)
        best = answer.levels["low"].score
        assert f'class="num recommended" data-level="low">{best.value:.3f} [{best.low:.3f}, {best.high:.3f}]' in (
            row.group(1)
        )
    assert re.search(r'<p class="fail unconverged">1 cell\(s\) did not reach .*<code>none-seed2</code>', section)
    assert '<a href="#answer">' in html
