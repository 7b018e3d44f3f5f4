"""The Makefile: every target documented, and the stages chained over files in pipeline order."""

from __future__ import annotations

import re
import subprocess

from tests.support import FIXED_BASE_ROBOTS, LEGGED_ROBOTS, ROBOT_NAMES
from tests.support import REPO as ROOT


def make(*args: str) -> str:
    return subprocess.run(["make", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout


def test_help_lists_every_phony_target_with_one_line():
    phony = re.search(r"^\.PHONY: (.*)$", (ROOT / "Makefile").read_text(), re.M).group(1).split()
    lines = make("--no-print-directory", "help").splitlines()
    listed = [line.split()[1] for line in lines]
    assert sorted(listed) == sorted(phony)
    assert all(len(line.split(None, 2)) == 3 for line in lines)  # "make <target> <description>"


def test_pipeline_runs_train_sweep_evaluate_report_over_files(tmp_path):
    """A dry run from nothing (-B: as on a fresh clone) shows every stage once, in dependency order."""
    commands = make("--no-print-directory", "-n", "-B", "pipeline", f"RUNS={tmp_path}").splitlines()
    stages = [m.group(1) for c in commands if (m := re.search(r"-m pipeline (\w+)", c))]
    order = [s for s in stages if s != "parity"]
    assert order == ["train", "evaluate", "sweep", "report"], stages
    assert stages.count("parity") == len(FIXED_BASE_ROBOTS)  # parity for every fixed-base robot, gated or not
    assert any(f"--out {tmp_path}/cartpole/report" in c for c in commands)


def _gated() -> list[str]:
    return re.search(r"^REGRESS_ROBOTS := (.*)$", (ROOT / "Makefile").read_text(), re.M).group(1).split()


def test_regress_trains_and_evaluates_every_gated_robot_then_gates(tmp_path):
    """`make regress` gates REGRESS_ROBOTS; a registered robot left out (the acrobot was, until its
    training reached its success threshold: a baseline with a floor of 0 could never fail) is said
    why in the Makefile."""
    gated = _gated()
    assert gated and set(gated) <= set(ROBOT_NAMES)
    commands = make("--no-print-directory", "-n", "-B", "regress", f"RUNS={tmp_path}").splitlines()
    makefile = (ROOT / "Makefile").read_text()
    for robot in ROBOT_NAMES:
        trained = any(f"configs/regress/{robot}.toml" in c and " train " in c for c in commands)
        evaluated = any(f"--out {tmp_path}/regress/{robot}/eval" in c for c in commands)
        if robot in gated:
            assert trained and evaluated, robot
        else:
            assert not trained and not evaluated, robot
            assert re.search(rf"^# {robot} is not gated", makefile, re.M), (
                f"the Makefile must say why {robot} is not gated"
            )
    assert "-m pipeline regress" in commands[-1] and f"{tmp_path}/regress/summary.md" in commands[-1]


def test_baseline_rewrites_the_gated_robots_only(tmp_path):
    commands = make("--no-print-directory", "-n", "-B", "baseline", f"RUNS={tmp_path}").splitlines()
    assert "-m pipeline baseline" in commands[-1]
    assert sorted(re.findall(rf"{tmp_path}/regress/(\w+)/eval", commands[-1])) == sorted(_gated())


def test_every_registered_robot_has_its_interface_check():
    """Fixed-base robots in ROBOTS (parity), legged ones in LEGGED_ROBOTS (contact conformance): a
    robot added to the registry and forgotten in the Makefile fails here."""
    makefile = (ROOT / "Makefile").read_text()
    listed = {
        key: re.search(rf"^{key} := (.*)$", makefile, re.M).group(1).split() for key in ("ROBOTS", "LEGGED_ROBOTS")
    }
    assert sorted(listed["ROBOTS"]) == sorted(FIXED_BASE_ROBOTS)
    assert sorted(listed["LEGGED_ROBOTS"]) == sorted(LEGGED_ROBOTS)
    commands = make("--no-print-directory", "-n", "-B", "conformance", "RUNS=/tmp/x").splitlines()
    for robot in LEGGED_ROBOTS:
        assert any(f"-m pipeline conformance --robot {robot}" in c for c in commands), robot


def _view_command(*overrides: str) -> str:
    commands = make("--no-print-directory", "-n", "view", "-o", "runs/cartpole/report/index.html", *overrides)
    return next(c for c in commands.splitlines() if "bin/rerun" in c)


def test_view_serves_on_localhost_unless_asked_otherwise():
    """rerun's own default --bind is 0.0.0.0: its web viewer (9090) and gRPC (9876) on every interface."""
    for display in ("DISPLAY=", "DISPLAY=:0"):  # the web viewer, and the native viewer's gRPC server
        assert re.search(r"--bind 127\.0\.0\.1\b", _view_command(display))
    assert re.search(r"--bind 0\.0\.0\.0\b", _view_command("DISPLAY=", "VIEW_ADDR=0.0.0.0"))
    hint = make("--no-print-directory", "-n", "view", "-o", "runs/cartpole/report/index.html", "DISPLAY=")
    assert "http://127.0.0.1:9090" in hint and "127.0.0.1 only" in hint
