"""`make calibrate`: record -> calibrate -> train on the calibrated nominal -> evaluate -> report, over files."""

from __future__ import annotations

import re
import subprocess

from pipeline.config import load_config
from tests.support import REPO


def test_calibrate_chains_record_calibrate_train_evaluate_report(tmp_path):
    commands = subprocess.run(
        ["make", "-C", str(REPO), "--no-print-directory", "-n", "-B", "calibrate", f"RUNS={tmp_path}", "PROFILE=mild"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.splitlines()
    stages = [m.group(1) for c in commands if (m := re.search(r"-m pipeline (\w+)", c))]
    assert stages == ["record", "calibrate", "train", "evaluate", "report"]
    folder = tmp_path / "calib" / "cartpole-mild"
    assert any(f"record --robot cartpole --profile mild --out {folder}/logs" in c for c in commands)
    assert any(f"train --config {folder}/config.toml" in c for c in commands)
    assert any(f"report --in {folder}/eval {folder}/calibration" in c for c in commands)


def test_the_written_config_is_the_experiment_plus_the_nominal_key(tmp_path):
    """The config rule's own command, run: EXP's config renamed, with the nominal beside it."""
    folder = tmp_path / "calib" / "cartpole-moderate"
    (folder / "calibration").mkdir(parents=True)
    (folder / "calibration" / "params.json").write_text('{"link_mass_scale": {"pole": 1.2}}')
    subprocess.run(
        [
            "make",
            "-C",
            str(REPO),
            "--no-print-directory",
            f"RUNS={tmp_path}",
            "-o",
            f"{folder}/calibration/params.json",
            f"{folder}/config.toml",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    config = load_config(folder / "config.toml")
    plain = load_config(REPO / "pipeline" / "configs" / "cartpole.toml")
    assert config.experiment.name == "cartpole-calibrated-moderate"
    assert config.nominal.params.link_mass_scale == {"pole": 1.2}
    assert config.randomization == plain.randomization and config.ppo == plain.ppo and config.train == plain.train
