"""The report's Calibration section: only with calibration input (a calibrate folder given, or the
calibrated nominal an evaluated policy was trained on); fitted against true parameters and overlays."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest

import robots
from pipeline.stages.calibrate import HELDOUT_PREDICTIONS, calibrate
from reports.build import report

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "calibration" / "cartpole_log"


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A quick calibrate of the example log (recorded at moderate: the truth is known), two groups."""
    out = tmp_path_factory.mktemp("cal") / "cal"
    calibrate(robots.load("cartpole"), FIXTURE, out, groups=("mass", "friction"), max_iter=5, max_delay=1)
    return out


def test_calibrate_writes_the_heldout_predictions_before_and_after(calibrated):
    table = pd.read_parquet(calibrated / HELDOUT_PREDICTIONS)
    assert set(table["model"]) == {"measured", "nominal", "calibrated"}
    assert {"run", "window", "start_s", "time_s", "q/slider", "q/hinge", "qd/slider", "qd/hinge"} <= set(table.columns)
    summary = json.loads((calibrated / "summary.json").read_text())
    measured, cal = (table[table["model"] == m].reset_index(drop=True) for m in ("measured", "calibrated"))
    assert len(measured) == len(cal) == summary["heldout"]["windows"] * round(1.0 / 0.02)
    # The RMSE the summary reports is that of these very predictions (slider position, metres).
    rmse = float(((cal["q/slider"] - measured["q/slider"]) ** 2).mean() ** 0.5)
    assert rmse == pytest.approx(summary["heldout"]["calibrated"]["position"]["slider"], rel=1e-9)


def figure_ids(html: str) -> list[str]:
    return re.findall(r'<div class="plot" id="plot-([\w-]+)"></div>', html)


def _section(html: str) -> str:
    found = re.search(r'<section id="calibration">(.*?)</section>', html, re.S)
    return found.group(1) if found else ""


def test_no_calibration_input_no_section(evaluated, tmp_path):
    html = report([evaluated[0]], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    assert not _section(html) and 'href="#calibration"' not in html
    assert not any(f.startswith("calibration") for f in figure_ids(html))


def test_a_calibrate_folder_given_adds_fitted_against_true_parameters(evaluated, calibrated, tmp_path):
    html = report([evaluated[0], calibrated], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    section = _section(html)
    summary = json.loads((calibrated / "summary.json").read_text())
    assert "<th>truth</th>" in section and "<th>CI covers truth</th>" in section
    for p in summary["parameters"]:
        row = re.search(rf"<code>{re.escape(p['key'])}</code>.*?</tr>", section, re.S).group(0)
        assert f"{p['value']:.4f}" in row and f"{p['truth']:.4f}" in row
        assert ("yes" if p["ci_covers_truth"] else "no") in row
    inertial = summary["inertial"]
    paragraph = re.search(r'<p class="note inertial-identifiability">(.*?)</p>', section, re.S).group(1)
    assert (
        f"identifies {inertial['identifiable_combinations']} combinations of the {inertial['parameters']}" in paragraph
    )
    calibrated_pct = 100 * inertial["torque_error_vs_truth"]["calibrated"]["overall"]
    assert f"RMS error {calibrated_pct:.1f} %" in paragraph
    assert "calibration-0" in figure_ids(html)
    traces = json.loads(json.loads(re.search(r'id="figure-data">(.*?)</script>', html, re.S).group(1))["calibration-0"])
    assert {t["name"] for t in traces["data"]} == {"measured", "nominal", "calibrated"}
    # The evaluation's own sections are still there.
    assert '<section id="headline">' in html and "gaps" in figure_ids(html)


def test_a_policy_trained_on_a_calibrated_nominal_brings_its_calibration(evaluated, policy_dir, calibrated, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(policy_dir, run / "policy")
    shutil.copytree(evaluated[0], run / "eval")
    config = json.loads((run / "policy" / "config.json").read_text())
    params = json.loads((calibrated / "params.json").read_text())
    config["nominal"] = {"path": str(calibrated / "params.json"), "params": params}
    (run / "policy" / "config.json").write_text(json.dumps(config))
    html = report([run / "eval"], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    section = _section(html)
    assert str(calibrated) in section and "the training nominal of" in section and "<th>truth</th>" in section
