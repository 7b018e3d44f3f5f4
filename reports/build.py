"""Report stage: evaluate and sweep outputs in, one self-contained ``index.html`` out (plus a Rerun
recording of paired episodes in every backend).

Reads files only, through :mod:`pipeline.artifacts`: it imports neither torch nor any simulator, so
a report can be rebuilt anywhere from the output folders alone (a test checks the imports in a
subprocess). Against committed baselines it applies the regression gate (:mod:`pipeline.gate`).

    OUT/index.html      the report (plotly inlined: opens offline from disk)
    OUT/recording.rrd   the first policy's paired episodes, every domain side by side
    OUT/report.json     the headline rows, for scripts
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from pipeline.artifacts import BASELINES_DIR, atomic_output, baseline_path, read_baseline
from pipeline.gate import GateResult, compare
from pipeline.metrics import BREAKING_FRACTION
from reports import calibration, figures, tables
from reports.inputs import Evaluation, ReportError, ReportInput, load_input
from reports.render import figure_json, render

TRAJECTORY_EPISODE = 0
RECORDING = "recording.rrd"


def _gates(inputs: list[ReportInput], baselines_dir: Path | None) -> tuple[dict[str, GateResult], dict[str, str]]:
    """Each evaluated experiment against its committed baseline, where one exists and pairs with it."""
    gates, paths = {}, {}
    if baselines_dir is None:
        return gates, paths
    for report_input in inputs:
        path = baseline_path(baselines_dir, report_input.name)
        if report_input.kind != "evaluate" or not path.is_file():
            continue
        evaluation = report_input.evaluations[0]
        try:
            baseline = read_baseline(path)
            gates[report_input.name] = compare(
                baseline, evaluation.summary, evaluation.episodes, origin=report_input.path
            )
        except ValueError as exc:  # a malformed baseline, unpaired episode counts: say so instead of a pass or fail
            print(f"note: baseline {path} not applied: {exc}")
            continue
        paths[report_input.name] = str(path)
    return gates, paths


def _figures(
    loaded: list[ReportInput], evaluations: list[Evaluation], traced: Evaluation | None, memory: list[dict]
) -> dict:
    """The report's figures by section; a section without data has none. ``memory``: the memory
    tables (:func:`reports.tables.memory_tables`), whose first sweep gets the memory figures (by
    target, and along the robustness sweeps when its cells have them)."""
    rows, domains, values = tables.gap_matrix(loaded)
    figs = {"gaps": figures.gap_heatmap(rows, domains, values, "policy / DR level")}
    sweep = next((i for i in loaded if i.kind == "sweep"), None)
    optional = {
        "robustness": figures.robustness(evaluations),
        "training": figures.training(evaluations),
        "correlation": figures.correlation(sweep) if sweep else None,
    }
    if memory:
        optional["memory"] = figures.memory(memory[0])
        optional["memory-curves"] = figures.memory_curves(memory[0])
    if traced is not None:
        optional["trajectories"] = figures.trajectories(traced, TRAJECTORY_EPISODE)
        optional["gait"] = figures.gait(traced, TRAJECTORY_EPISODE)  # legged robots only
    figs.update({k: v for k, v in optional.items() if v is not None})
    return figs


def _recording(traced: Evaluation | None, folder: Path) -> str:
    """Write the Rerun recording of ``traced`` into ``folder``; its file name, or '' when there is none."""
    if traced is None:
        return ""
    from reports.recording import write_recording

    try:
        write_recording(traced.eval_dir, folder / RECORDING)
    except ValueError as exc:  # e.g. a user URDF whose meshes cannot be found: the report still stands
        print(f"note: no recording: {exc}")
        return ""
    return RECORDING


def _page(
    inputs: list[Path], loaded: list[ReportInput], traced: Evaluation | None, gates: dict, calibrations=(), **context
) -> str:
    """index.html; ``context``: the headline, the gates' baseline paths and the recording's name;
    ``calibrations``: the "Calibration" section's folders (none: no section)."""
    evaluations = [e for i in loaded for e in i.evaluations]
    parity, parity_path = tables.parity_rows(evaluations)
    episodes = tables.episode_records(evaluations)
    memory = tables.memory_tables(loaded)
    figs = _figures(loaded, evaluations, traced, memory)
    overlays = {f"calibration-{i}": calibration.overlay(c) for i, c in enumerate(calibrations)}
    figs.update({name: fig for name, fig in overlays.items() if fig is not None})
    return render(
        "index.html.j2",
        title=", ".join(dict.fromkeys(i.name for i in loaded)),
        generated_utc=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        input_paths=[str(p) for p in inputs],
        has_sweep=any(i.kind == "sweep" for i in loaded),
        failed_cells=[c.to_dict() for i in loaded for c in i.failed_cells],
        parity_passed=parity["passed"] if parity else None,
        verdict_rule=tables.VERDICT_RULE,
        gates=gates,
        figures={name: figure_json(fig) for name, fig in figs.items()},
        breaking_fraction=BREAKING_FRACTION,
        robustness_omitted=tables.omitted_sweeps(evaluations),
        parity_flag=tables.PARITY_FLAG,
        parity=parity,
        parity_path=parity_path,
        trajectory_episode=TRAJECTORY_EPISODE,
        trajectory_policy=traced.label if traced else "",
        episodes=episodes,
        episode_columns=tables.episode_columns(evaluations),
        memory_sweeps=memory,
        answers=tables.answer_tables(loaded),
        episode_domains=sorted({r["domain"] for r in episodes}),
        provenance=tables.provenance(evaluations),
        calibrations=calibration.context(list(calibrations)),
        **context,
    )


def _calibrations(inputs: list[Path], loaded: list[ReportInput]) -> list[calibration.Calibration]:
    """Calibrate folders given as inputs, then those the evaluated policies were trained on (one each)."""
    given = [calibration.read_calibration(Path(p)) for p in inputs if calibration.is_calibration(Path(p))]
    linked = calibration.of_evaluations([e for i in loaded for e in i.evaluations])
    out = []
    for c in given + linked:
        same = next((i for i, o in enumerate(out) if o.path.resolve() == c.path.resolve()), None)
        if same is None:
            out.append(c)
        else:  # given and linked: one section naming the policies trained on it
            out[same] = dataclasses.replace(out[same], used_by=out[same].used_by + c.used_by)
    return out


def report(
    inputs: list[Path],
    out_dir: Path,
    baselines_dir: Path | None = BASELINES_DIR,
    recording: bool = True,
) -> Path:
    """Build the report of ``inputs`` (evaluate or sweep folders, and calibrate folders for the
    "Calibration" section: ``reports.calibration``) into ``out_dir``; returns index.html."""
    if not inputs:
        raise ReportError("no input folder given")
    loaded = [load_input(Path(p)) for p in inputs if not calibration.is_calibration(Path(p))]
    calibrations = _calibrations(inputs, loaded)
    gates, gate_paths = _gates(loaded, baselines_dir)
    headline = tables.headline(loaded, gates)
    # The trajectories of the first policy that has them (an evaluate input before sweep cells).
    traced = next((e for i in loaded for e in i.evaluations if e.trajectories is not None), None)
    with atomic_output(Path(out_dir), replace=True) as tmp:
        recording_name = _recording(traced, tmp) if recording else ""
        html = _page(
            inputs,
            loaded,
            traced,
            gates,
            calibrations,
            headline=headline,
            gate_paths=gate_paths,
            recording=recording_name,
        )
        (tmp / "index.html").write_text(html, encoding="utf-8")
        (tmp / "report.json").write_text(
            json.dumps(
                {
                    "inputs": [str(p) for p in inputs],
                    "headline": [dataclasses.asdict(r) for r in headline],
                    "gates": {k: g.passed for k, g in gates.items()},
                },
                indent=2,
            )
        )
    return Path(out_dir) / "index.html"
