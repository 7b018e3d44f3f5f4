"""record and calibrate: the joint-log format, recovery of known parameter errors, bad input."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import robots
from pipeline.artifacts import StageError
from pipeline.calibration.logs import LogError, log_columns, read_logs
from pipeline.stages.calibrate import calibrate
from pipeline.stages.record import record
from randomization.profiles import PROFILES, make_profile

REPO = Path(__file__).resolve().parents[2]
FIXTURE = REPO / "tests" / "fixtures" / "calibration" / "cartpole_log"
"""A small recorded log folder (cart-pole, proxy, moderate: 2 x 4 s train, 1 x 3 s held out), the
README's example; rebuilt by ``python -m pipeline record --robot cartpole --profile moderate --runs 2
--heldout 1 --duration 4 --out tests/fixtures/calibration/cartpole_log``."""
KNOWN = make_profile("known", mass_error=0.2, viscous_damping=0.05, coulomb_friction=0.05)
"""Physics errors only: the MuJoCo model class holds the truth, so a fit must find it."""


@pytest.fixture(scope="module")
def cartpole():
    return robots.load("cartpole")


@pytest.fixture(scope="module")
def known_logs(tmp_path_factory, cartpole):
    out = tmp_path_factory.mktemp("logs") / "known"
    record(cartpole, KNOWN, out, backend="mujoco", runs=2, heldout=1, duration_s=4.0, seed=3)
    return out


def test_record_writes_the_documented_columns_and_sensor_model(tmp_path, cartpole):
    out = tmp_path / "logs"
    record(cartpole, PROFILES["moderate"], out, runs=1, heldout=1, duration_s=2.0)
    meta = json.loads((out / "log.json").read_text())
    assert meta["robot"] == "cartpole" and meta["command"] == "torque" and meta["dt_s"] == pytest.approx(0.02)
    assert meta["joint_names"] == ["slider", "hinge"] and meta["actuated"] == ["slider"]
    train, held = sorted((out / "train").glob("*.parquet")), sorted((out / "heldout").glob("*.parquet"))
    assert len(train) == 1 and len(held) == 1
    frame = pd.read_parquet(train[0])
    assert list(frame.columns) == log_columns(cartpole.joint_names, cartpole.actuated)
    assert list(frame.columns) == ["time_s", "cmd/slider", "q/slider", "q/hinge", "qd/slider", "qd/hinge"]
    assert len(frame) == 100 and np.all(np.diff(frame["time_s"]) > 0)
    # moderate: control-period jitter of +-1 physics step shows in time_s, the command moves, and the
    # pole starts hanging (pi) read through noise and bias.
    assert len(np.unique(np.round(np.diff(frame["time_s"]), 6))) > 1
    assert frame["cmd/slider"].abs().max() > 1.0
    assert frame["q/hinge"].iloc[0] != np.pi and abs(frame["q/hinge"].iloc[0] - np.pi) < 0.02
    # The held-out run is a different signal.
    assert not np.allclose(pd.read_parquet(held[0])["cmd/slider"], frame["cmd/slider"])


def test_record_refuses_a_legged_robot(tmp_path):
    with pytest.raises(StageError, match="floating base"):
        record(robots.load("go1"), PROFILES["moderate"], tmp_path / "x", duration_s=2.0)


def test_calibrate_recovers_known_parameter_errors(tmp_path, cartpole, known_logs):
    summary = calibrate(cartpole, known_logs, tmp_path / "cal", groups=("mass", "damping", "friction"))
    params = json.loads((tmp_path / "cal" / "params.json").read_text())
    # Truth: masses x 1.2, damping and friction + 0.05 on both joints (slider nominal damping 0.1).
    assert params["link_mass_scale"]["cart"] == pytest.approx(1.2, rel=0.02)
    assert params["link_mass_scale"]["pole"] == pytest.approx(1.2, rel=0.02)
    assert params["joint_damping_delta"]["hinge"] == pytest.approx(0.05, rel=0.1)
    assert params["joint_friction_delta"]["hinge"] == pytest.approx(0.05, rel=0.1)
    assert 0.1 + params["joint_damping_delta"]["slider"] == pytest.approx(0.15, rel=0.1)
    assert summary["delay_steps"] == 0
    held = summary["heldout"]
    assert held["reduction"] > 0.9
    rows = {r["key"]: r for r in summary["parameters"]}
    assert rows["link_mass_scale.pole"]["truth"] == pytest.approx(1.2)
    assert abs(rows["link_mass_scale.pole"]["error_rel"]) < 0.02
    # The inertial torque score: the nominal's torques are the truth's / 1.2 (every mass x 1.2),
    # the fit's within its masses' 2 %.
    torque = summary["inertial"]["torque_error_vs_truth"]
    assert torque["nominal"]["overall"] == pytest.approx(1 - 1 / 1.2, rel=1e-6)
    assert torque["calibrated"]["overall"] < 0.02


def test_the_example_log_is_accepted(tmp_path, cartpole):
    summary = calibrate(cartpole, FIXTURE, tmp_path / "cal", groups=("mass", "lag"), max_iter=5)
    assert (tmp_path / "cal" / "params.json").is_file()
    assert summary["heldout"]["calibrated"]["normalised"] < summary["heldout"]["nominal"]["normalised"]
    assert set(json.loads((tmp_path / "cal" / "params.json").read_text())["link_mass_scale"]) == {"cart", "pole"}


def _copy(tmp_path) -> Path:
    folder = tmp_path / "logs"
    shutil.copytree(FIXTURE, folder)
    return folder


def _edit_run(folder: Path, change) -> None:
    path = sorted((folder / "train").glob("*.parquet"))[0]
    frame = pd.read_parquet(path)
    change(frame).to_parquet(path, index=False)


def test_a_missing_column_is_named(tmp_path, cartpole):
    folder = _copy(tmp_path)
    _edit_run(folder, lambda f: f.drop(columns=["qd/hinge"]))
    with pytest.raises(LogError, match=r"missing column\(s\) qd/hinge"):
        read_logs(folder, cartpole)


def test_nan_samples_are_refused(tmp_path, cartpole):
    folder = _copy(tmp_path)

    def poke(f):
        f.loc[5:7, "q/slider"] = np.nan
        return f

    _edit_run(folder, poke)
    with pytest.raises(LogError, match=r"3 row\(s\) with NaN or infinite samples \(in q/slider\)"):
        read_logs(folder, cartpole)


def test_a_different_joint_set_is_refused(tmp_path, cartpole):
    folder = _copy(tmp_path)
    meta = json.loads((folder / "log.json").read_text())
    meta["joint_names"] = ["hinge", "slider"]
    (folder / "log.json").write_text(json.dumps(meta))
    with pytest.raises(LogError, match=r"joint_names: the logs' joints \(hinge, slider\) differ"):
        read_logs(folder, cartpole)
    with pytest.raises(LogError, match="the logs are of 'cartpole', not 'acrobot'"):
        read_logs(FIXTURE, robots.load("acrobot"))


def test_too_few_samples_are_refused(tmp_path, cartpole):
    folder = _copy(tmp_path)
    _edit_run(folder, lambda f: f.iloc[:30])
    for extra in (folder / "train").glob("*.parquet"):
        if extra != sorted((folder / "train").glob("*.parquet"))[0]:
            extra.unlink()
    with pytest.raises(LogError, match="too few samples to fit"):
        calibrate(cartpole, folder, tmp_path / "cal")
    assert not (tmp_path / "cal").exists()


def test_cli_bad_logs_are_one_line_and_exit_2(tmp_path):
    folder = _copy(tmp_path)
    (folder / "log.json").unlink()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline",
            "calibrate",
            "--robot",
            "cartpole",
            "--logs",
            folder,
            "--out",
            tmp_path / "o",
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "log.json: missing" in result.stderr


def test_cli_takes_threads_and_shows_the_fits_progress(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", "calibrate", "--robot", "cartpole", "--logs", FIXTURE]
        + ["--out", tmp_path / "cal", "--fit", "mass", "--iterations", "2", "--threads", "1"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "fit 2 parameters" in result.stdout and (tmp_path / "cal" / "params.json").is_file()
    assert "calibrate cartpole" in result.stderr  # the Levenberg-Marquardt iterations' bar
