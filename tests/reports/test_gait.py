"""The gait (contact-schedule) diagram: its bars are the recorded contact flags, one row per foot and
a panel per domain, in legged reports only."""

from __future__ import annotations

import re
import shutil
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from pipeline.artifacts.evaluation import FOOT_CONTACT_PREFIX, foot_contact_column, foot_force_column
from reports import figures
from reports.build import report

FEET = ("FR_foot", "FL_foot", "RR_foot", "RL_foot")
DT_S = 0.02


def legged_table(rng: np.random.Generator, lengths: dict[str, int]) -> pd.DataFrame:
    frames = []
    for domain, length in lengths.items():
        frame = {"domain": domain, "episode": 0, "step": np.arange(length), "time_s": (np.arange(length) + 1) * DT_S}
        for foot in FEET:
            contact = rng.random(length) < 0.6
            frame[foot_force_column(foot)] = np.where(contact, 40.0, 0.0)
            frame[foot_contact_column(foot)] = contact
        frames.append(pd.DataFrame(frame))
    return pd.concat(frames, ignore_index=True)


def covered_steps(trace, length: int) -> np.ndarray:
    """The steps a trace's bars cover (step k spans [k dt, (k + 1) dt])."""
    covered = np.zeros(length, dtype=bool)
    for base, width in zip(trace.base, trace.x, strict=True):
        covered[int(round(base / DT_S)) : int(round((base + width) / DT_S))] = True
    return covered


def test_the_bars_are_the_recorded_contact_flags():
    lengths = {"mujoco": 60, "pybullet": 60, "proxy-my <profile>": 35}  # an episode that ended early
    table = legged_table(np.random.default_rng(0), lengths)
    fig = figures.gait(SimpleNamespace(trajectories=table), episode=0)
    traces = {(t.name, t.y[0] if len(t.y) else None): t for t in fig.data}
    assert len(fig.data) == len(lengths) * len(FEET)
    for domain, length in lengths.items():
        rows = table[table["domain"] == domain]
        for foot in FEET:
            trace = next(t for t in fig.data if t.name == figures.esc(domain) and set(t.y) <= {foot})
            np.testing.assert_array_equal(covered_steps(trace, length), rows[foot_contact_column(foot)].to_numpy())
    assert "proxy-my &lt;profile&gt;" in {name for name, _ in traces}  # user names are escaped
    titles = [a.text for a in fig.layout.annotations]
    source = table[table["domain"] == "mujoco"][[foot_contact_column(f) for f in FEET]].to_numpy()
    target = table[table["domain"] == "pybullet"][[foot_contact_column(f) for f in FEET]].to_numpy()
    agree = re.search(r"agrees with the source on (\d+)%", titles[1]).group(1)
    assert int(agree) == round(100 * (source == target).mean())


def test_contact_intervals_of_runs():
    time_s = (np.arange(8) + 1) * DT_S
    start, end = figures.contact_intervals(time_s, np.array([1, 1, 0, 0, 1, 0, 1, 1], bool))
    np.testing.assert_allclose(start, [0.0, 0.08, 0.12])
    np.testing.assert_allclose(end, [0.04, 0.10, 0.16])


def test_no_gait_without_foot_contacts():
    table = pd.DataFrame({"domain": ["mujoco"], "episode": [0], "step": [0], "time_s": [DT_S], "q/slider": [0.0]})
    assert figures.gait(SimpleNamespace(trajectories=table)) is None
    assert figures.gait(SimpleNamespace(trajectories=None)) is None


def _sections(html: str) -> list[str]:
    return re.findall(r'<section id="([^"]+)"', html)


@pytest.mark.parametrize("legged", [False, True], ids=["fixed-base", "with-feet"])
def test_the_gait_section_is_in_legged_reports_only(evaluated, tmp_path, legged):
    eval_dir = tmp_path / "eval"
    shutil.copytree(evaluated[0], eval_dir)
    if legged:  # the cart-pole's trajectories with foot contacts added: the report's legged path
        table = pd.read_parquet(eval_dir / "trajectories.parquet")
        rng = np.random.default_rng(1)
        for foot in FEET:
            table[foot_contact_column(foot)] = rng.random(len(table)) < 0.5
        table.to_parquet(eval_dir / "trajectories.parquet")
    html = report([eval_dir], tmp_path / "report", baselines_dir=None, recording=False).read_text()
    old = ["headline", "gaps", "robustness", "training", "correlation", "parity", "trajectories", "episodes-section"]
    assert _sections(html) == [*old[:7], *(["gait"] if legged else []), *old[7:], "provenance"]
    assert ('href="#gait"' in html) is legged and ("plot-gait" in html) is legged
    assert FOOT_CONTACT_PREFIX not in html or legged
