"""Report stage (reports.build): rendering from evaluate and sweep output files, escaping, strict templates, imports."""

from __future__ import annotations

import ast
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jinja2
import pandas as pd
import pytest

from pipeline.artifacts import SweepSummary, write_sweep_aggregate
from pipeline.cli import main
from pipeline.stages.evaluate import evaluate
from pipeline.stages.regress import baseline as write_baselines
from pipeline.stages.sweep import Cell, analyse
from reports.build import report
from reports.render import environment, format_number, render
from tests.support import REPO

SECTIONS = ("headline", "gaps", "robustness", "training", "correlation", "parity", "trajectories", "provenance")
HOSTILE = '<script>alert("x")</script> & <b>bold</b>'


def figure_ids(html: str) -> list[str]:
    return re.findall(r'<div class="plot" id="plot-([a-z]+)"></div>', html)


def make_sweep(out: Path, cells: list[tuple[str, int, Path]], policy_dir: Path) -> Path:
    """A sweep output folder from finished evaluations, aggregated by the sweep stage's own analysis."""
    frames, records = [], []
    for level, seed, eval_dir in cells:
        cell = Cell(level, seed)
        shutil.copytree(eval_dir, out / "cells" / cell.name / "eval")
        shutil.copytree(policy_dir, out / "cells" / cell.name / "policy")
        episodes = pd.read_parquet(eval_dir / "episodes.parquet")
        episodes = episodes[episodes["parameter"] == ""]
        frames.append(episodes.assign(cell=cell.name, level=level, train_seed=seed))
        records.append({"cell": cell.name, "level": level, "seed": seed, "status": "ok"})
    records.append(
        {"cell": "high-seed9", "level": "high", "seed": 9, "status": "failed", "error": "RuntimeError: boom"}
    )
    table = pd.concat(frames, ignore_index=True).drop(columns="seed").rename(columns={"train_seed": "seed"})
    summary = {"experiment": "fixture-sweep", "cells": records, **analyse(table, [Cell(c[0], c[1]) for c in cells])}
    write_sweep_aggregate(out, SweepSummary.from_dict(summary), table)
    return out


@pytest.fixture(scope="module")
def second_eval(policy_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval1") / "run"
    evaluate(policy_dir, out, episodes=6, seed=1, sweep_episodes=2, progress=False, workers=2)
    return out


@pytest.fixture(scope="module")
def sweep_dir(evaluated, second_eval, policy_dir, tmp_path_factory):
    cells = [("none", 1, evaluated[0]), ("low", 1, second_eval), ("low", 2, evaluated[0])]
    return make_sweep(tmp_path_factory.mktemp("sweep") / "sweep", cells, policy_dir)


def test_evaluate_report_has_every_section_and_the_summary_numbers(evaluated, tmp_path):
    eval_dir, summary = evaluated
    index = report([eval_dir], tmp_path / "report", baselines_dir=None, recording=False)
    html = index.read_text()
    for section in SECTIONS:
        assert f'<section id="{section}">' in html
    assert set(figure_ids(html)) == {"gaps", "robustness", "training", "trajectories"}
    data = json.loads(re.search(r'id="figure-data">(.*?)</script>', html, re.S).group(1))
    assert set(data) == set(figure_ids(html))
    headline = json.loads((tmp_path / "report" / "report.json").read_text())["headline"]
    assert {r["target"]: r["gap"] for r in headline} == {t: v["gap"] for t, v in summary["targets"].items()}
    for target, t in summary["targets"].items():
        assert f'data-target="{target}"' in html and f"{t['gap']['value']:+.3f}" in html
    # Self-contained: plotly inlined, nothing fetched from the network.
    markup = re.sub(r"<script.*?</script>", "", html, flags=re.S)  # plotly.js itself holds link strings
    assert "Plotly.newPlot" in html and not re.search(r'(src|href)="(https?:)?//', markup)
    episodes = json.loads(re.search(r'id="episode-data">(.*?)</script>', html, re.S).group(1))
    assert len(episodes) == 6 * (1 + len(summary["targets"]))


def test_sweep_report_has_levels_correlation_and_the_failed_cell(sweep_dir, tmp_path):
    index = report([sweep_dir], tmp_path / "report", baselines_dir=None, recording=False)
    html = index.read_text()
    assert set(figure_ids(html)) == {"gaps", "robustness", "training", "correlation", "trajectories"}
    summary = json.loads((sweep_dir / "summary.json").read_text())
    for level, targets in summary["levels"].items():
        for target, t in targets.items():
            assert f'data-scope="DR level {level}" data-target="{target}"' in html
            assert f"{t['gap']['value']:+.3f}" in html
    assert "high-seed9" in html and "RuntimeError: boom" in html
    assert "SRCC" in html


def test_user_provided_names_are_escaped(evaluated, tmp_path):
    eval_dir = tmp_path / "eval"
    shutil.copytree(evaluated[0], eval_dir)
    summary = json.loads((eval_dir / "summary.json").read_text())
    summary["experiment"] = HOSTILE
    summary["targets"][HOSTILE] = summary["targets"].pop("proxy-mild")
    (eval_dir / "summary.json").write_text(json.dumps(summary))
    for name in ("episodes.parquet", "trajectories.parquet"):
        table = pd.read_parquet(eval_dir / name)
        table["domain"] = table["domain"].replace("proxy-mild", HOSTILE)
        table.to_parquet(eval_dir / name)
    html = report([eval_dir], tmp_path / "report", baselines_dir=None, recording=False).read_text()
    assert "<script>alert" not in html and "<b>bold</b>" not in html
    assert "&lt;script&gt;alert(&#34;x&#34;)&lt;/script&gt; &amp; &lt;b&gt;bold&lt;/b&gt;" in html
    # Inside the embedded JSON, < and > are escaped so the data cannot close its script element.
    assert "\\u003cscript\\u003ealert" in html


def test_a_missing_template_variable_is_an_error_not_a_blank():
    with pytest.raises(jinja2.UndefinedError):
        environment().from_string("gap {{ gap }}").render()
    with pytest.raises(jinja2.UndefinedError, match="generated_utc"):
        render("index.html.j2", title="x")


def test_report_reads_files_only(evaluated, tmp_path):
    code = (
        "import sys; from pathlib import Path; from reports.build import report; "
        f"report([Path({str(evaluated[0])!r})], Path({str(tmp_path / 'r')!r}), baselines_dir=None); "
        "loaded = [m for m in ('torch', 'rsl_rl', 'mujoco', 'pybullet', 'pinocchio', 'pipeline.sim') if m in sys.modules]; "
        "print(loaded); sys.exit(1 if loaded else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "r" / "index.html").is_file() and (tmp_path / "r" / "recording.rrd").is_file()


def test_bad_input_is_exit_2_with_nothing_written(tmp_path, capsys):
    assert main(["report", "--in", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r")]) == 2
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "summary.json").write_text("{not json")
    assert main(["report", "--in", str(tmp_path / "bad"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "nowhere" in err[0] and "not valid JSON" in err[1]
    assert not (tmp_path / "r").exists()


def test_report_over_several_inputs_and_the_cli(evaluated, sweep_dir, tmp_path, capsys):
    out = tmp_path / "report"
    assert main(["report", "--in", str(evaluated[0]), str(sweep_dir), "--out", str(out), "--no-recording"]) == 0
    html = (out / "index.html").read_text()
    assert 'data-scope="DR level none"' in html and f'data-scope="{evaluated[1]["experiment"]}"' in html
    assert str(out / "index.html") in capsys.readouterr().out


CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--no-first-run",
    "--disable-quic",
    "--disable-component-update",
    "--disable-sync",
]
SCREENSHOT = REPO / "runs" / "test-artifacts" / "report.png"


def _browser():
    """Headless Debian Chromium driven by Playwright (its own browser download is never used)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if sync_playwright is None or not CHROMIUM.is_file():
        missing = "playwright" if sync_playwright is None else str(CHROMIUM)
        if os.environ.get("CI"):
            pytest.fail(f"{missing} is missing in CI; .ci/run installs Debian's chromium and the test extras")
        pytest.skip(f"{missing} not installed (Debian package 'chromium'); CI installs it")
    return sync_playwright


def test_report_renders_in_headless_chromium(sweep_dir, tmp_path):
    sync_playwright = _browser()
    index = report([sweep_dir], tmp_path / "report", baselines_dir=None)
    summary = json.loads((sweep_dir / "summary.json").read_text())
    with sync_playwright() as p:
        # A new empty profile each run; --headless comes from headless=True.
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors, requests = [], []
            page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(index.as_uri(), wait_until="load")
            page.wait_for_function("document.querySelectorAll('#episodes tbody tr').length > 0")
            plots = page.evaluate(
                "Array.from(document.querySelectorAll('div.plot')).map(d => [d.id, d.querySelectorAll('svg.main-svg').length])"
            )
            cells = page.evaluate(
                "Array.from(document.querySelectorAll('#headline-table tbody tr')).map(r => "
                "[r.dataset.scope, r.dataset.target, r.querySelector('td.gap').textContent.trim(), "
                "r.querySelector('td.ci').textContent.trim()])"
            )
            page.fill("#episode-filter", "pybullet")
            filtered = page.evaluate(
                "Array.from(document.querySelectorAll('#episodes tbody tr td:nth-child(4)')).map(td => td.textContent)"
            )
            SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(SCREENSHOT), full_page=True)
        finally:
            browser.close()
    assert errors == []
    assert requests == [index.as_uri()], "the report must not fetch anything"
    assert len(plots) == 5 and all(n > 0 for _, n in plots), plots
    expected = [
        [
            f"DR level {level}",
            target,
            format_number(t["gap"]["value"], 3, True),
            # a level with one seed has no interval over seeds: NaN bounds, shown as n/a
            f"[{format_number(t['gap']['ci_low'], 3, True)}, {format_number(t['gap']['ci_high'], 3, True)}]",
        ]
        for level, targets in summary["levels"].items()
        for target, t in targets.items()
    ]
    assert cells == expected
    assert filtered and set(filtered) == {"pybullet"}
    assert SCREENSHOT.stat().st_size > 10_000


def _edit(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _copy(eval_dir: Path, out: Path, change=None) -> Path:
    shutil.copytree(eval_dir, out)
    if change is not None:
        _edit(out / "summary.json", change)
    return out


def _learned(data: dict) -> None:
    """As if the fixture policy (2 PPO iterations, no successful episode) had learned its task:
    `baseline` refuses a policy below its success threshold."""
    data["source"]["success"] = {"value": 1.0, "ci_low": 0.9, "ci_high": 1.0}


def test_headline_passes_or_fails_against_a_committed_baseline(evaluated, tmp_path):
    summary = evaluated[1]
    eval_dir = _copy(evaluated[0], tmp_path / "eval", _learned)
    baselines = tmp_path / "baselines"
    [(path, _)] = write_baselines([eval_dir], baselines)
    assert path == baselines / f"{summary['experiment']}.json"
    html = report([eval_dir], tmp_path / "same", baselines_dir=baselines, recording=False).read_text()
    assert html.count('<span class="pass"') == len(summary["targets"]) and '<span class="fail"' not in html
    baseline = json.loads(path.read_text())
    baseline["targets"]["pybullet"]["scores"] = [s + 0.2 for s in baseline["source"]["scores"]]  # stricter
    path.write_text(json.dumps(baseline))
    html = report([eval_dir], tmp_path / "strict", baselines_dir=baselines, recording=False).read_text()
    assert html.count('<span class="fail"') == 1 and 'data-target="pybullet"' in html
    headline = json.loads((tmp_path / "strict" / "report.json").read_text())["headline"]
    assert [r["target"] for r in headline if r["baseline"] == "fail"] == ["pybullet"]


def test_a_gap_without_an_interval_gets_no_verdict_it_cannot_support():
    """A DR level with one seed has NaN bounds (no spread over seeds is estimable): HEAD called such a
    small gap "degrades"; the verdict is "unknown" unless the gap alone fails."""
    from reports.tables import verdict

    nan = float("nan")
    assert verdict({"value": 0.1, "ci_low": nan, "ci_high": nan}) == "unknown"
    assert verdict({"value": 0.01, "ci_low": nan, "ci_high": nan}) == "unknown"
    assert verdict({"value": 0.3, "ci_low": nan, "ci_high": nan}) == "fails to transfer"
    assert verdict({"value": 0.01, "ci_low": -0.01, "ci_high": 0.03}) == "transfers"
    assert verdict({"value": 0.1, "ci_low": 0.05, "ci_high": 0.15}) == "degrades"


def _headline(report_dir: Path) -> list[dict]:
    return json.loads((report_dir / "report.json").read_text())["headline"]


def test_every_row_of_a_parity_overridden_evaluation_is_flagged(evaluated, policy_dir, tmp_path):
    """An evaluation reported with --allow-parity-failure: every headline row says so, and so does
    every row of a sweep level one of whose cells was (HEAD showed them as trustworthy numbers)."""
    overridden = _copy(evaluated[0], tmp_path / "eval", lambda d: d.update(parity_override=True))
    html = report([overridden], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    rows = _headline(tmp_path / "r")
    assert rows and all(r["flag"] == "parity failed: numbers not trustworthy" for r in rows)
    assert html.count('<span class="fail flag">parity failed: numbers not trustworthy</span>') == len(rows)
    clean = report([evaluated[0]], tmp_path / "clean", baselines_dir=None, recording=False).read_text()
    assert all(r["flag"] == "" for r in _headline(tmp_path / "clean")) and 'class="fail flag"' not in clean

    cells = [("none", 1, evaluated[0]), ("low", 1, overridden), ("low", 2, evaluated[0])]
    sweep = make_sweep(tmp_path / "sweep", cells, policy_dir)
    report([sweep], tmp_path / "rs", baselines_dir=None, recording=False)
    flags = {(r["scope"], r["flag"]) for r in _headline(tmp_path / "rs")}
    assert flags == {("DR level none", ""), ("DR level low", "parity failed: numbers not trustworthy")}


def _robustness_traces(html: str) -> list[dict]:
    figures = json.loads(re.search(r'id="figure-data">(.*?)</script>', html, re.S).group(1))
    return json.loads(figures["robustness"])["data"]


def test_robustness_figure_shows_point_bands_the_breaking_interval_and_omitted_sweeps(evaluated, tmp_path):
    """Each curve has its per-point 95 % CI band (from the summary's ci_low/ci_high), the breaking
    point's CI is drawn where it exists, and sweeps left out are named with their reasons under the
    figure (HEAD drew bare lines and said nothing of omitted sweeps)."""
    import numpy as np

    from pipeline import metrics

    episodes = pd.read_parquet(evaluated[0] / "episodes.parquet")

    def with_intervals(data):
        for parameter, curve in data["robustness"].items():
            rows = episodes[episodes["domain"] == f"sweep-{parameter}"]
            points = [rows[rows["severity"] == s]["normalised_score"].to_numpy() for s in curve["severities"]]
            data["robustness"][parameter] = metrics.robustness_curve(
                curve["severities"], points, np.random.default_rng(0)
            )
        # one curve whose breaking point has an interval, whatever the tiny policy scored
        first = next(iter(data["robustness"].values()))
        first["breaking_point_ci"] = {"low": first["severities"][1], "high": None, "no_break_fraction": 0.3}
        data["robustness_omitted"] = {"pd_gain_error": "'cartpole' is torque-driven: PD gains do not act on it"}

    eval_dir = _copy(evaluated[0], tmp_path / "eval", with_intervals)
    summary = json.loads((eval_dir / "summary.json").read_text())
    html = report([eval_dir], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    traces = _robustness_traces(html)
    bands = [t for t in traces if t.get("fill") == "toself"]
    assert len(bands) == len(summary["robustness"])
    for band, curve in zip(bands, summary["robustness"].values(), strict=True):
        n = len(curve["severities"])
        assert band["y"][:n] == pytest.approx(curve["ci_high"]) and band["y"][n:] == pytest.approx(
            curve["ci_low"][::-1]
        )
    first = next(iter(summary["robustness"].values()))
    # in the first parameter's panel (plotly's first subplot axes are "x" and "y")
    [interval] = [t for t in traces if t["name"].endswith("breaking point 95 % CI") and t["xaxis"] == "x"]
    assert interval["x"] == [first["severities"][1], first["severities"][-1]]  # high beyond the grid: to its end
    assert "beyond the grid" in interval["hovertemplate"]
    assert interval["y"] == pytest.approx([metrics.BREAKING_FRACTION * first["nominal_score"]] * 2)
    sentence = re.search(r'<p class="note" id="robustness-omitted">(.*?)</p>', html, re.S).group(1)
    assert "<code>pd_gain_error</code>" in sentence and "torque-driven: PD gains do not act on it" in sentence


def test_robustness_bands_of_older_outputs_and_of_several_seeds(evaluated, sweep_dir, tmp_path):
    """Summaries without intervals get them from their episodes; a DR level's seeds get the crossed
    seeds x episodes interval at each point."""
    html = report([evaluated[0]], tmp_path / "r", baselines_dir=None, recording=False).read_text()
    assert len([t for t in _robustness_traces(html) if t.get("fill") == "toself"]) == len(evaluated[1]["robustness"])
    html = report([sweep_dir], tmp_path / "rs", baselines_dir=None, recording=False).read_text()
    bands = {t["name"] for t in _robustness_traces(html) if t.get("fill") == "toself"}
    assert bands == {"DR level none 95 % CI", "DR level low 95 % CI"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0:
            names.add(node.module)
    return names


def test_the_import_rule_reports_use_the_files_layer_and_pipeline_does_not_use_reports():
    """reports/ imports only pipeline.artifacts, pipeline.metrics and pipeline.gate of the pipeline
    (and robots in recording.py); nothing in pipeline/ but the command line imports reports."""
    allowed = ("pipeline.artifacts", "pipeline.metrics", "pipeline.gate")
    for path in sorted((REPO / "reports").glob("*.py")):
        for name in _imports(path):
            top = name.split(".")[0]
            if top == "pipeline":
                assert name.startswith(allowed), f"{path.name} imports {name}"
            elif top == "robots":
                assert path.name == "recording.py", f"{path.name} imports {name}"
    for path in sorted((REPO / "pipeline").rglob("*.py")):
        if path.name != "cli.py" or path.parent.name != "pipeline":
            bad = [n for n in _imports(path) if n.split(".")[0] == "reports"]
            assert not bad, f"{path.relative_to(REPO)} imports {bad}"
