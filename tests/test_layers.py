"""The layers: each package imports only the ones below it (robots < randomization < pipeline <
reports), robots/ imports no engine, and only the command line reaches from pipeline/ into reports/."""

from __future__ import annotations

import ast

import pytest

from tests.support import REPO

ORDER = ("robots", "randomization", "pipeline", "reports")
ENGINES = ("mujoco", "pinocchio", "pybullet", "torch", "rsl_rl")


def _imports(path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _files(package: str):
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("package", ORDER)
def test_a_package_imports_only_the_layers_below_it(package):
    above = ORDER[ORDER.index(package) + 1 :]
    for path in _files(package):
        if path == REPO / "pipeline" / "cli.py":
            continue  # the command line builds reports: the one allowed reach upwards
        bad = sorted(n for n in _imports(path) if n.split(".")[0] in above)
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_robots_import_no_engine():
    for path in _files("robots"):
        bad = sorted(n for n in _imports(path) if n.split(".")[0] in ENGINES)
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_the_files_layer_and_statistics_import_no_engine_and_no_stage():
    paths = [*_files("pipeline/artifacts"), REPO / "pipeline" / "metrics.py", REPO / "pipeline" / "gate.py"]
    for path in paths:
        names = _imports(path)
        bad = sorted(
            n for n in names if n.split(".")[0] in ENGINES or n.startswith(("pipeline.stages", "pipeline.sim"))
        )
        assert not bad, f"{path.relative_to(REPO)} imports {bad}"
