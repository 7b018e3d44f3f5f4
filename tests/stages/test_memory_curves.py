"""Policy memory along the robustness curves (issue 18): per memory variant, each robustness-sweep
parameter's points (latency and motor lag first), the variant's proxy score and its difference from
the reference variant paired by (DR level, seed) and episode, with the crossed CIs of the memory
comparison; unconverged cells stay out; a sweep without a memory axis or without robustness rows
has the summary it had before the curves existed."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import metrics
from pipeline.artifacts import SOURCE_DOMAIN, CellRecord, SweepSummary, write_sweep_aggregate
from pipeline.stages import sweep as sweep_stage
from pipeline.stages import sweep_analysis
from pipeline.stages.sweep import Cell
from pipeline.stages.sweep_analysis import analyse
from randomization.profiles import ROBUSTNESS_GRID
from reports.build import report
from tests.support import CONFIGS, cell_episodes, train_record

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "memory_curves"
VARIANTS = ("none", "gru")
LEVELS = ("low", "medium")
SEEDS = (1, 2, 3)
TARGET = "proxy-moderate"
LAG, LATENCY = "motor_time_constant_s", "latency_steps"
EPISODES, POINT_EPISODES = 12, 8
HIGH_LAG_S = 0.04
"""From this motor lag on, gru scores 0.15 higher than none at every point of the lag curve; below
it, and along latency, the two variants score the same but for episode noise."""
LIFT = 0.15
UNCONVERGED = "gru-medium-seed2"
"""Scores 1.0 higher at every lag point: with it, gru would look far better at every lag."""


def _cell_rows(rng, points_rng, memory, level, seed, start, point_start) -> list[pd.DataFrame]:
    """One cell's source and target episodes (drawn from ``rng``) and its latency and motor-lag
    robustness points (from ``points_rng``: the golden summaries, which never saw the points, stay
    what they are whatever the robustness grid holds)."""
    cell = Cell(level, seed, memory).name
    columns = {} if memory is None else {"memory": memory}
    offset = 0.02 * seed
    source = np.clip(start + offset + rng.normal(0, 0.02, EPISODES), 0, 1)
    target = source - 0.2 + rng.normal(0, 0.03, EPISODES)
    frames = [
        cell_episodes(domain, scores, cell, level, seed, severity=np.nan, **columns)
        for domain, scores in ((SOURCE_DOMAIN, source), (TARGET, target))
    ]
    for parameter in (LATENCY, LAG):
        for k, severity in enumerate(ROBUSTNESS_GRID[parameter]):
            lift = LIFT if memory == "gru" and parameter == LAG and severity >= HIGH_LAG_S else 0.0
            lift += 1.0 if cell == UNCONVERGED and parameter == LAG else 0.0
            scores = point_start + offset - 0.1 * k + lift + points_rng.normal(0, 0.03, POINT_EPISODES)
            frames.append(
                cell_episodes(
                    f"sweep-{parameter}",
                    scores,
                    cell,
                    level,
                    seed,
                    parameter=parameter,
                    severity=float(severity),
                    **columns,
                )
            )
    return frames


def sweep_table(seed: int = 7, variants=VARIANTS) -> tuple[pd.DataFrame, list[Cell]]:
    """A sweep's episode table, every cell on the same episodes (a shared start effect), with
    robustness rows; ``variants`` None: no memory axis."""
    rng, points_rng = np.random.default_rng(seed), np.random.default_rng([seed, 1])
    start, point_start = rng.uniform(0.5, 0.9, EPISODES), points_rng.uniform(0.6, 0.9, POINT_EPISODES)
    cells = [Cell(level, s, m) for m in (variants or (None,)) for level in LEVELS for s in SEEDS]
    frames = [f for c in cells for f in _cell_rows(rng, points_rng, c.memory, str(c.level), c.seed, start, point_start)]
    return pd.concat(frames, ignore_index=True), cells


def records(cells: list[Cell]) -> list[CellRecord]:
    """Every cell finished; UNCONVERGED ran out of its budget."""
    out = []
    for c in cells:
        data = {
            "cell": c.name,
            "level": c.level,
            "seed": c.seed,
            "status": "ok",
            "train": train_record(c.name != UNCONVERGED),
        }
        out.append(CellRecord.from_dict(data if c.memory is None else {**data, "memory": c.memory}))
    return out


def summary_text(table: pd.DataFrame, cells: list[Cell]) -> str:
    """The sweep's summary.json as the stage writes it (``write_sweep_aggregate``'s JSON)."""
    rs = records(cells)
    analysis = analyse(table, cells, records=rs)
    data = {"experiment": "memory-curves", "cells": [r.to_dict() for r in rs], **analysis}
    return json.dumps(SweepSummary.from_dict(data).to_file_dict(), indent=2, default=str)


GOLDEN = {
    "memory-without-robustness-rows": lambda: _without_points(*sweep_table()),
    "robustness-rows-without-memory": lambda: sweep_table(variants=None),
}
"""The synthetic sweeps whose summaries were written by the code before the curves existed
(``FIXTURES/<name>.json``); the memory sweep with its robustness rows summarised as the first."""


def _without_points(table: pd.DataFrame, cells: list[Cell]) -> tuple[pd.DataFrame, list[Cell]]:
    return table[table["parameter"] == ""], cells


# --- the analysis


def _paired_by_hand(table: pd.DataFrame, parameter: str, severity: float, left_out=()) -> tuple[metrics.Estimate, int]:
    """gru minus none at one robustness point, over the (level, seed) pairs both have (cells in
    ``left_out`` dropped): the crossed interval of the per-pair, per-episode differences."""
    rows = table[(table["parameter"] == parameter) & (table["severity"] == severity) & ~table["cell"].isin(left_out)]
    wide = {
        m: g.pivot_table(index=["level", "seed"], columns="episode", values="normalised_score")
        for m, g in rows.groupby("memory")
    }
    pairs = wide["gru"].index.intersection(wide["none"].index)
    difference = wide["gru"].loc[pairs].to_numpy() - wide["none"].loc[pairs].to_numpy()
    return metrics.crossed_mean(difference), len(pairs)


def test_a_variant_better_only_at_high_lag_is_measurably_better_only_there():
    table, cells = sweep_table()
    memory = analyse(table, cells, records=records(cells))["memory"]
    curves = memory["gru"]["curves"]
    assert list(curves) == [LATENCY, LAG]  # latency and lag first, not the grid's order (lag, latency)
    lag = curves[LAG]
    assert lag["severities"] == list(ROBUSTNESS_GRID[LAG])
    at = dict(zip(lag["severities"], lag["points"], strict=True))
    for severity, point in at.items():
        expected, pairs = _paired_by_hand(table, LAG, severity, left_out=[UNCONVERGED])
        assert point["score_difference"] == pytest.approx(expected.as_dict())
        assert point["versus"] == "none" and point["paired_policies"] == pairs == 5
        assert point["paired_episodes"] == POINT_EPISODES
        d = point["score_difference"]
        if severity >= HIGH_LAG_S:
            assert d["ci_low"] > 0 and d["value"] == pytest.approx(LIFT, abs=0.05)
        else:
            assert d["ci_low"] < 0 < d["ci_high"]
    # the gap of a point is from the curve's nominal point: none at the nominal point itself
    assert at[0.0]["gap"] == {"value": 0.0, "ci_low": 0.0, "ci_high": 0.0}
    assert at[0.08]["gap"]["value"] == pytest.approx(4 * 0.1 - LIFT, abs=0.03)  # 4 grid steps lost, less the lift
    for point in curves[LATENCY]["points"]:  # no lift along latency
        assert point["score_difference"]["ci_low"] < 0 < point["score_difference"]["ci_high"]
    reference = memory["none"]["curves"][LAG]["points"]
    assert all("score_difference" not in p and "versus" not in p for p in reference)
    assert reference[0]["policies"] == 6  # the reference's own cells are all converged


def test_unconverged_cells_stay_out_of_the_curves():
    """UNCONVERGED scores 1.0 higher along the whole lag curve: with it, gru's difference at lag 0
    would be 1/6 higher (one pair in six); left out, its pair is dropped from every point and from
    the variant's own score."""
    table, cells = sweep_table()
    kept = analyse(table, cells, records=records(cells))["memory"]["gru"]["curves"][LAG]["points"][0]
    everything = analyse(table, cells)["memory"]["gru"]["curves"][LAG]["points"][0]  # no records: no one left out
    assert kept["paired_policies"] == 5 and kept["policies"] == 5
    assert everything["paired_policies"] == 6 and everything["policies"] == 6
    assert kept["score_difference"]["ci_low"] < 0 < kept["score_difference"]["ci_high"]
    with_it, _ = _paired_by_hand(table, LAG, 0.0)
    assert everything["score_difference"] == pytest.approx(with_it.as_dict())
    assert everything["score_difference"]["value"] > kept["score_difference"]["value"] + 1.0 / 6 - 0.02
    gru = table[(table["memory"] == "gru") & (table["parameter"] == LAG) & (table["severity"] == 0.0)]
    converged = gru[gru["cell"] != UNCONVERGED]
    assert kept["score"]["value"] == pytest.approx(converged["normalised_score"].mean())


def test_memory_curves_list_latency_and_lag_first_then_the_grid():
    assert set(sweep_analysis.MEMORY_CURVES_FIRST) <= set(ROBUSTNESS_GRID)  # names of real sweeps
    points = pd.DataFrame({"parameter": ["noise_scale", "mass_error", LAG, LATENCY, "not-in-the-grid"]})
    assert sweep_analysis.curve_parameters(points) == [LATENCY, LAG, "mass_error", "noise_scale"]


@pytest.mark.parametrize("name", list(GOLDEN))
def test_without_memory_or_robustness_points_the_summary_is_byte_identical(name):
    """Summaries written by the code before the curves existed (FIXTURES), byte for byte."""
    assert summary_text(*GOLDEN[name]()) + "\n" == (FIXTURES / f"{name}.json").read_text()


def test_robustness_points_add_the_curves_and_nothing_else():
    data = json.loads(summary_text(*sweep_table()))
    for variant in data["memory"].values():
        assert list(variant)[-1] == "curves" and list(variant.pop("curves")) == [LATENCY, LAG]
    before = (FIXTURES / "memory-without-robustness-rows.json").read_text()
    assert json.dumps(data, indent=2) + "\n" == before


# --- what the sweep prints


def test_the_sweep_command_prints_each_variant_along_each_curve(monkeypatch, capsys):
    from pipeline import cli

    table, cells = sweep_table()
    rs = records(cells)
    data = {"experiment": "memory-curves", "cells": [r.to_dict() for r in rs], **analyse(table, cells, records=rs)}
    summary = SweepSummary.from_dict(data).to_file_dict()
    monkeypatch.setattr(sweep_stage, "sweep", lambda *args, **kwargs: summary)
    cli.main(["sweep", "--config", str(CONFIGS / "cartpole.toml"), "--out", "unused"])
    lines = [line for line in capsys.readouterr().out.splitlines() if " along " in line]
    assert len(lines) == 2 and lines[0].startswith(f"memory gru vs none along {LATENCY}: ")
    assert lines[0].endswith("; no CI excludes 0 (5 cell pairs)")
    d = summary["memory"]["gru"]["curves"][LAG]["points"][-1]["score_difference"]
    assert lines[1] == (
        f"memory gru vs none along {LAG}: {d['value']:+.3f} [{d['ci_low']:+.3f}, {d['ci_high']:+.3f}] at 0.08; "
        "CI above 0 at 0.04, 0.08 (5 cell pairs)"
    )


# --- the report, from real cell folders


@pytest.fixture(scope="module")
def curve_sweep(evaluated, policy_dir, tmp_path_factory) -> Path:
    """A memory sweep folder of real cell folders (none and gru x seeds 1-2, each a copy of one
    evaluation with its robustness sweeps): identical cells but for gru's +0.3 at the last lag."""
    out = tmp_path_factory.mktemp("memory-curves") / "sweep"
    train = json.loads((policy_dir / "summary.json").read_text())
    train.pop("schema_version", None)
    cells = [Cell("low", seed, m) for m in VARIANTS for seed in (1, 2)]
    for cell in cells:
        shutil.copytree(evaluated[0], out / "cells" / cell.name / "eval")
        shutil.copytree(policy_dir, out / "cells" / cell.name / "policy")
        record = {"cell": cell.name, "level": "low", "seed": cell.seed, "memory": cell.memory, "status": "ok"}
        (out / "cells" / cell.name / "cell.json").write_text(json.dumps({**record, "train": train}))
    table, rs = sweep_stage._collect(out, cells)
    lifted = (table["memory"] == "gru") & (table["parameter"] == LAG) & (table["severity"] == ROBUSTNESS_GRID[LAG][-1])
    table.loc[lifted, "normalised_score"] += 0.3
    data = {"experiment": "memory-curves", "cells": [r.to_dict() for r in rs], **analyse(table, cells, records=rs)}
    write_sweep_aggregate(out, SweepSummary.from_dict(data), table)
    return out


def test_the_report_shows_each_variant_along_each_robustness_sweep(curve_sweep, tmp_path):
    html = report([curve_sweep], tmp_path / "report", baselines_dir=None, recording=False).read_text()
    section = html[html.index('<section id="memory">') :]
    section = section[: section.index("</section>")]
    parameters = re.findall(r'<table class="memory-curve-table" data-sweep="[^"]*" data-parameter="([^"]*)">', section)
    assert parameters[:2] == [LATENCY, LAG] and len(parameters) > 2  # then the rest of the grid
    assert parameters[2:] == [p for p in ROBUSTNESS_GRID if p in parameters[2:]]
    table = re.search(rf'data-parameter="{LAG}">(.*?)</table>', section, re.S).group(1)
    rows = re.findall(r'<tr data-memory="([^"]*)" data-row="([^"]*)">(.*?)</tr>', table, re.S)
    assert [(m, kind) for m, kind, _ in rows] == [("none", "score"), ("gru", "score"), ("gru", "difference")]
    cells = dict(re.findall(r'<td class="num[^"]*" data-value="([^"]*)">(.*?)</td>', rows[2][2]))
    assert list(cells) == [str(v) for v in ROBUSTNESS_GRID[LAG]]
    assert cells["0.08"].startswith("<strong>+0.300 [+0.300, +0.300]")  # identical cells: no spread
    assert cells["0.0"] == "+0.000 [+0.000, +0.000]"
    figures = json.loads(re.search(r'id="figure-data">(.*?)</script>', html, re.S).group(1))
    traces = json.loads(figures["memory-curves"])["data"]
    differences = [t for t in traces if t["xaxis"] == "x4"]  # the lag row's difference panel
    assert [t["name"] for t in differences] == ["gru"] and differences[0]["x"] == list(ROBUSTNESS_GRID[LAG])
    assert differences[0]["y"][-1] == pytest.approx(0.3) and differences[0]["y"][0] == 0
    assert 'id="plot-memory-curves"' in section
