"""The sweep benchmark's accounting: wall and CPU seconds of a command and of every process it started
(an orphan included, as Ray's workers are), and the ratio's ceiling and bound."""

import json
import subprocess
import sys

import pytest

from pipeline import bench_sweep

BUSY_S = 0.4
BUSY = f"import time\nt = time.process_time()\nwhile time.process_time() - t < {BUSY_S}: pass\n"
ORPHAN = (
    "import subprocess, sys\n"
    # a grandchild that outlives its parent: it is adopted, measured and waited for
    f"subprocess.Popen([sys.executable, '-c', {BUSY!r} + 'import time; time.sleep(0.3)'])\n" + BUSY
)


def _timed_cpu(code: str) -> dict:
    """``bench_sweep._timed_cpu`` of ``python -c code``, run in a fresh interpreter: adopting orphans
    stays with the process that asked (not this test session)."""
    probe = (
        "import json, os, sys\n"
        "from pipeline import bench_sweep\n"
        "adopted = bench_sweep._adopt_orphans()\n"
        "try:\n"
        "    wall, cpu = bench_sweep._timed_cpu([sys.executable, '-c', sys.argv[1]])\n"
        "except subprocess.CalledProcessError as error:\n"
        "    wall, cpu = None, error.returncode\n"
        "try:\n"
        "    os.waitpid(-1, os.WNOHANG)\n"
        "    left = True\n"
        "except ChildProcessError:\n"
        "    left = False\n"
        "print(json.dumps({'adopted': adopted, 'wall': wall, 'cpu': cpu, 'left': left}))\n"
    )
    done = subprocess.run([sys.executable, "-c", "import subprocess\n" + probe, code], capture_output=True, text=True)
    result = json.loads(done.stdout)
    if not result["adopted"]:
        pytest.skip("no PR_SET_CHILD_SUBREAPER here (Linux only)")
    return result


def test_cpu_seconds_of_a_command():
    result = _timed_cpu(BUSY)
    assert BUSY_S <= result["cpu"] <= result["wall"] + 0.1  # one thread: at most its wall time


def test_an_orphaned_grandchild_counts_and_is_waited_for():
    result = _timed_cpu(ORPHAN)
    assert result["cpu"] >= 2 * BUSY_S - 0.05
    assert not result["left"]  # nothing left running beside the next run


def test_a_failed_command_raises():
    result = _timed_cpu("raise SystemExit(3)")
    assert result["wall"] is None and result["cpu"] == 3


def test_ratio_ceiling_and_bound():
    one = {"wall_s": 60.0, "cpu_s": 75.0, "cores_used": 1.25}
    two = {"wall_s": 40.0, "cpu_s": 76.0, "cores_used": 1.9}
    assert bench_sweep._ratio(one, two, cores=2) == {"ratio": 1.5, "ceiling": 1.6, "bound": 1.58}


def test_fastest_of_repeats_keeps_every_wall_time():
    rows = [{"wall_s": 31.0, "cpu_s": 60.0}, {"wall_s": 29.5, "cpu_s": 58.0}]
    assert bench_sweep._fastest(rows) == {"wall_s": 29.5, "cpu_s": 58.0, "walls_s": [31.0, 29.5]}
