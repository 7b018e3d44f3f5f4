"""Command-line entry point: ``python -m pipeline <command>``. main() only parses arguments."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.artifacts import BASELINES_DIR, ArtifactError, StageError, atomic_write_text
from pipeline.config import ConfigError
from pipeline.gate import DELTA, GateError
from pipeline.policy_io import ContractError
from randomization import ParamError
from reports.inputs import ReportError
from robots import RobotError

# Errors a user can cause: one readable line and exit code 2, never a traceback.
USER_ERRORS = (RobotError, ParamError, ConfigError, StageError, ContractError, ArtifactError, ReportError, GateError)


def _add_robot_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument(
        "--robot",
        metavar="NAME",
        help="a registered robot (see `python -m pipeline robots`), or a robot folder given as a path (my_robots/ur5/)",
    )
    group.add_argument(
        "--urdf", metavar="PATH", type=Path, help="your own URDF (package:// meshes are resolved or dropped)"
    )
    parser.add_argument(
        "--repair",
        action="store_true",
        help="with --urdf: replace zero or unphysical link inertias by a solid box or sphere of the link's mass "
        "sized from its collision geometry (each change printed as a note) instead of refusing the URDF",
    )


def cmd_robots(args: argparse.Namespace) -> int:
    import robots

    names = robots.available() if args.urdf is None else [None]
    rows = []
    for name in names:
        r = robots.resolve(name, args.urdf, args.repair) if name is None else robots.load(name)
        for note in r.urdf.notes if args.repair else ():
            print(f"note: {note}")
        rows.append((r.name, ", ".join(r.joint_names), ", ".join(r.actuated), r.actuator_kind))
    widths = [max(len(row[i]) for row in rows + [("name", "joints", "actuated", "actuator")]) for i in range(4)]
    print("  ".join(h.ljust(w) for h, w in zip(("name", "joints", "actuated", "actuator"), widths, strict=True)))
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)))
    return 0


def cmd_parity(args: argparse.Namespace) -> int:
    import robots
    from pipeline.sim.parity import format_table, parity_json, run_parity

    robot = robots.resolve(args.robot, args.urdf, args.repair)
    for note in robot.urdf.notes:
        print(f"note: {note}")
    rows = run_parity(robot, samples=args.samples, seed=args.seed, duration_s=args.duration)
    print(format_table(robot, rows))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(parity_json(robot, rows), indent=2))
    failed = [r for r in rows if not r.passed]
    if failed:
        print(f"parity FAILED: {len(failed)} of {len(rows)} checks above tolerance", file=sys.stderr)
        return 1
    print(f"parity passed: {len(rows)} checks")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline.config import load_config, with_memory
    from pipeline.stages.train import train

    config = load_config(args.config)
    if args.memory is not None:
        config = with_memory(config, args.memory)
    if args.seed is not None:
        config = dataclasses.replace(config, experiment=dataclasses.replace(config.experiment, seed=args.seed))
    summary = train(config, args.out, iterations=args.iterations, device=args.device, resume=args.resume)
    print(
        f"trained {config.experiment.name}: success {summary['success_rate']:.0%}, "
        f"normalised score {summary['mean_normalised_score']:.2f}, {summary['iterations']} iterations, "
        f"{summary['train_wall_time_s']:.0f} s, {summary['steps_per_s']:.0f} steps/s -> {args.out}"
    )
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from pipeline.stages.evaluate import DEFAULT_TARGETS, evaluate

    summary = evaluate(
        args.policy,
        args.out,
        targets=args.targets or DEFAULT_TARGETS,
        episodes=args.episodes,
        seed=args.seed,
        sweeps=not args.no_sweeps,
        sweep_episodes=args.sweep_episodes,
        profiles_file=args.profiles,
        workers=args.workers,
        allow_parity_failure=args.allow_parity_failure,
    )
    if summary.get("parity_override"):
        print("warning: backend parity FAILED; these gaps may measure the interface, not the physics", file=sys.stderr)
    source = summary["source"]["mean_score"]["value"]
    print(f"source (mujoco nominal): score {source:.2f}, success {summary['source']['success']['value']:.0%}")
    for name, t in summary["targets"].items():
        gap = t["gap"]
        print(
            f"{name:<18} score {t['mean_score']['value']:.2f}  gap {gap['value']:+.3f} "
            f"[{gap['ci_low']:+.3f}, {gap['ci_high']:+.3f}]  success {t['success']['value']:.0%}"
        )
        if t.get("metrics"):
            print(f"{'':<18} {_metrics_line(t['metrics'], summary['metric_definitions'])}")
    if summary.get("first_break"):
        print(_first_break_line(summary["first_break"]))
    print(f"-> {args.out}")
    return 0


def _metrics_line(values: dict, definitions: dict) -> str:
    """A target's evaluation metrics: value (difference from the source) each, in the task's units."""
    parts = []
    for name, m in values.items():
        value, diff, unit = m["value"]["value"], m["difference"]["value"], definitions[name]["unit"]
        if definitions[name]["summary"] == "share":
            parts.append(f"{name} {value:.0%} ({diff:+.0%})")
        else:
            parts.append(f"{name} {value:.3g} {unit} ({diff:+.3g})")
    return "  ".join(parts)


def _first_break_line(first: dict) -> str:
    """Which robustness sweep breaks the policy first (``FirstBreak``)."""
    if first["parameter"] is None:
        return f"breaks first: none of the {len(first['rescaled'])} sweeps breaks within its grid"
    return (
        f"breaks first: {first['parameter']} at {first['breaking_point']:g} "
        f"({first['rescaled_severity']:.2f} of its grid; first in {first['first_share']:.0%} of resamples)"
    )


def _ci(estimate: dict | None, spec: str) -> str:
    """' [low, high]' of an estimate's interval, or '' when there is none."""
    if not estimate:
        return ""
    return f" [{estimate['ci_low']:{spec}}, {estimate['ci_high']:{spec}}]"


def _print_answer(summary: dict) -> None:
    """Per target, the DR level to train with (or that no level is better), and the cells left out."""
    from pipeline.artifacts import SweepSummary

    record = SweepSummary.from_dict(summary)
    for target, answer in (record.answer or {}).items():
        versus = (answer.versus_none or {}).get(answer.recommended)
        against = (
            ""
            if versus is None
            else f"; {answer.recommended} - none {versus.value:+.3f}{_ci(versus.as_dict(), '+.3f')}"
        )
        print(f"answer: {answer.sentence(target)}{against}")
    if record.unconverged:
        print(
            f"{len(record.unconverged)} cell(s) did not reach the success threshold within their budget and are "
            f"left out of every comparison between levels: {', '.join(record.unconverged)}"
        )


def _print_memory_curves(summary: dict) -> None:
    """Per memory variant but the reference and robustness parameter (latency and motor lag first):
    the paired score difference at the last, most severe swept value, and the values where its CI
    lies wholly above or below 0; the whole curve is in summary.json and the report."""
    for variant, entry in summary.get("memory", {}).items():
        for parameter, curve in (entry.get("curves") or {}).items():
            compared = [
                (v, p) for v, p in zip(curve["severities"], curve["points"], strict=True) if p.get("score_difference")
            ]
            if not compared:
                continue  # the reference, or no paired cells
            value, point = compared[-1]
            d = point["score_difference"]
            above = [f"{v:g}" for v, p in compared if p["score_difference"]["ci_low"] > 0]  # NaN: neither
            below = [f"{v:g}" for v, p in compared if p["score_difference"]["ci_high"] < 0]
            where = [f"CI {side} 0 at {', '.join(vs)}" for side, vs in (("above", above), ("below", below)) if vs]
            print(
                f"memory {variant} vs {point['versus']} along {parameter}: {d['value']:+.3f}{_ci(d, '+.3f')} at "
                f"{value:g}; {'; '.join(where) or 'no CI excludes 0'} ({point['paired_policies']} cell pairs)"
            )


def cmd_sweep(args: argparse.Namespace) -> int:
    from pipeline.config import load_config
    from pipeline.stages.sweep import sweep

    summary = sweep(
        load_config(args.config),
        args.out,
        executor=args.executor,
        address=args.address,
        workers=args.workers,
        analyse_only=args.analyse_only,
    )
    failed = [c["cell"] for c in summary["cells"] if c.get("status") != "ok"]
    for level, targets in summary["levels"].items():
        gaps = ", ".join(
            f"{t} {v['gap']['value']:+.3f} [{v['gap']['ci_low']:+.3f}, {v['gap']['ci_high']:+.3f}]"
            for t, v in targets.items()
        )
        print(f"level {level}: {gaps}")
    _print_answer(summary)
    for variant, entry in summary.get("memory", {}).items():
        for target, m in entry["targets"].items():
            versus = ""
            if m.get("score_difference") is not None:
                d = m["score_difference"]
                versus = f", vs {m['versus']} {d['value']:+.3f}{_ci(d, '+.3f')}"
            print(
                f"memory {variant}: {target} score {m['score']['value']:.3f}{_ci(m['score'], '.3f')}{versus}"
                f" ({m['policies']} policies)"
            )
    _print_memory_curves(summary)
    for target, c in summary["correlation"].items():
        print(
            f"{target:<18} SRCC {c['spearman']:+.2f}{_ci(c.get('spearman_ci'), '+.2f')}  "
            f"Pearson {c['pearson']:+.2f}{_ci(c.get('pearson_ci'), '+.2f')}  "
            f"MMRV {c['mmrv']:.3f}{_ci(c.get('mmrv_ci'), '.3f')}  ({c['policies']} policies)"
        )
    if failed:
        print(f"{len(failed)} cell(s) failed: {', '.join(failed)} (see their cell.json)", file=sys.stderr)
    print(f"-> {args.out}")
    return 1 if failed else 0


def cmd_report(args: argparse.Namespace) -> int:
    from reports.build import report

    index = report(args.inputs, args.out, baselines_dir=args.baselines, recording=not args.no_recording)
    print(f"report: {index}")
    recording = index.parent / "recording.rrd"
    if recording.is_file():
        print(f"recording: {recording} (open with `make view`)")
    return 0


def cmd_regress(args: argparse.Namespace) -> int:
    from pipeline.gate import format_markdown
    from pipeline.stages.regress import regress

    results = regress(
        args.eval, args.baselines, delta=args.delta, summary_path=args.summary, allow_new_targets=args.allow_new_targets
    )
    print(format_markdown(results))
    if not all(r.passed for r in results):
        failed = [r.experiment for r in results if not r.passed]
        print(f"regression gate FAILED: {', '.join(failed)}", file=sys.stderr)
        for failure in (f for r in results for f in r.failures):
            print(f"  {failure}", file=sys.stderr)
        return 1
    return 0


def cmd_baseline(args: argparse.Namespace) -> int:
    from pipeline.stages.regress import baseline

    for path, record in baseline(args.eval, args.baselines):
        gaps = ", ".join(f"{t} {v.gap.value:+.3f}" for t, v in record.targets.items())
        print(f"rewrote baseline {path}: source success {record.source.success:.0%}; {gaps}")
    return 0


def _add_robots_parser(sub) -> None:
    p = sub.add_parser("robots", help="list the registered robots (name, joints, actuated joints)")
    p.add_argument("--urdf", metavar="PATH", type=Path, help="describe your own URDF instead")
    p.add_argument(
        "--repair",
        action="store_true",
        help="with --urdf: replace zero or unphysical link inertias by a solid box or sphere of the link's mass "
        "sized from its collision geometry (each change printed as a note) instead of refusing the URDF",
    )
    p.set_defaults(func=cmd_robots)


def cmd_conformance(args: argparse.Namespace) -> int:
    import robots
    from pipeline.sim.conformance import conformance_json, format_table, run_conformance
    from robots.legged import legged_from_urdf

    if args.urdf is not None:
        feet = [f for f in args.feet.split(",") if f] if args.feet else None
        robot = legged_from_urdf(args.urdf, feet, args.srdf, args.kp, args.kd, args.repair)
    else:
        if args.feet or args.srdf or args.repair:
            raise robots.RobotError(
                "--feet, --srdf and --repair go with --urdf (a registered robot names them in robot.toml)"
            )
        robot = robots.load(args.robot)
    rows = run_conformance(robot, samples=args.samples, seed=args.seed)
    print(format_table(robot, rows))
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(conformance_json(robot, rows), indent=2))
    failed = [r for r in rows if r.status == "FAIL"]
    disagree = [r for r in rows if r.status == "disagree"]
    if failed:
        print(f"conformance FAILED: {len(failed)} of {len(rows)} checks", file=sys.stderr)
        return 1
    tail = f"; {len(disagree)} cross-engine disagreement(s) with a stated cause" if disagree else ""
    print(f"conformance passed: {len(rows)} checks{tail}")
    return 0


def _add_conformance_parser(sub) -> None:
    p = sub.add_parser(
        "conformance",
        help="floating base and ground contact in every engine: free fall, standing, drop, friction onset, joint limit",
    )
    _add_robot_args(p)
    p.add_argument(
        "--feet",
        metavar="LINKS",
        help="with --urdf: foot links, comma-separated (default: leaf links with a sphere collision)",
    )
    p.add_argument(
        "--srdf", type=Path, metavar="PATH", help="with --urdf: take the stand pose from this SRDF's 'standing' state"
    )
    p.add_argument(
        "--kp", type=float, default=30.0, help="with --urdf: PD stiffness of every joint, N·m/rad (default 30)"
    )
    p.add_argument(
        "--kd", type=float, default=1.0, help="with --urdf: PD damping of every joint, N·m·s/rad (default 1)"
    )
    p.add_argument(
        "--samples", type=int, default=16, help="random airborne states for the free-fall check (default 16)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for those states and torques (default 0)")
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the table as JSON")
    p.set_defaults(func=cmd_conformance)


def _add_parity_parser(sub) -> None:
    p = sub.add_parser(
        "parity",
        help="check that MuJoCo, PyBullet and Pinocchio agree (accelerations, 1 s rollouts), nominal and perturbed",
    )
    _add_robot_args(p)
    p.add_argument(
        "--samples", type=int, default=64, help="random states for the acceleration check (at least 1; default 64)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed for states, torques and command sequences (default 0)")
    p.add_argument(
        "--duration", type=float, default=1.0, metavar="S", help="rollout length in simulated seconds (default 1)"
    )
    p.add_argument("--json", type=Path, metavar="PATH", help="also write the table as JSON")
    p.set_defaults(func=cmd_parity)


def _add_train_parser(sub) -> None:
    p = sub.add_parser("train", help="train a policy with rsl-rl PPO in domain-randomised, batched MuJoCo")
    p.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="experiment config (pipeline/configs/*.toml)"
    )
    p.add_argument(
        "--out", required=True, type=Path, metavar="DIR", help="output folder (must not exist unless --resume)"
    )
    p.add_argument("--seed", type=int, help="override experiment.seed")
    p.add_argument(
        "--memory",
        metavar="SPEC",
        help="override policy.memory: none, history-K (the last K observations stacked), gru or lstm",
    )
    p.add_argument("--iterations", type=int, help="override train.iterations (with --resume: iterations to add)")
    p.add_argument("--device", choices=("cpu", "cuda"), help="override train.device")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue your own run from DIR/checkpoint.pt and replace DIR when done (read with "
        "torch.load(weights_only=True): tensors and numbers only, never rsl-rl's unpickling runner.load)",
    )
    p.set_defaults(func=cmd_train)


def _add_evaluate_parser(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="evaluate a policy in MuJoCo, PyBullet and the reality proxy, with paired episodes"
    )
    p.add_argument(
        "--policy",
        required=True,
        type=Path,
        metavar="DIR",
        help="a train output folder (policy.pt + policy.json), or yours (policy.onnx or policy.pt + contract.toml)",
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (must not exist)")
    p.add_argument("--targets", nargs="+", metavar="T", help="mujoco-dr, pybullet, proxy-<profile> (default: all)")
    p.add_argument("--episodes", type=int, default=100, help="paired episodes per target (default 100)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (default 0)")
    p.add_argument("--sweep-episodes", type=int, default=20, help="episodes per robustness-sweep point (default 20)")
    p.add_argument("--no-sweeps", action="store_true", help="skip the per-parameter robustness sweeps")
    p.add_argument("--profiles", type=Path, metavar="FILE", help="TOML with extra [[profile]] reality profiles")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core); results do not depend on it")
    p.add_argument(
        "--allow-parity-failure",
        action="store_true",
        help="report gaps even when backend parity fails (every row is flagged and the gate fails it)",
    )
    p.set_defaults(func=cmd_evaluate)


def _add_sweep_parser(sub) -> None:
    p = sub.add_parser("sweep", help="train and evaluate a grid of DR levels x seeds; gaps per level, SRCC and MMRV")
    p.add_argument(
        "--config", required=True, type=Path, metavar="FILE", help="experiment config with a [sweep] section"
    )
    p.add_argument(
        "--out",
        required=True,
        type=Path,
        metavar="DIR",
        help="output folder (a rerun runs only the cells whose inputs changed, and failed ones)",
    )
    p.add_argument(
        "--executor", choices=("process", "ray"), default="process", help="local process pool (default) or Ray"
    )
    p.add_argument(
        "--analyse-only",
        action="store_true",
        help="run no cell: summarise the finished cells in --out as they are (e.g. after an upgrade of the"
        " analysis, which would otherwise retrain every cell: the cells' hashes include the code)",
    )
    p.add_argument(
        "--address",
        help="join a running Ray cluster, e.g. HEAD_IP:6379 (with --executor ray; default: start a local one);"
        " the sweep ships the code, cells return their files to this machine, which writes --out",
    )
    p.add_argument("--workers", type=int, help="process-pool workers (default: one per core)")
    p.set_defaults(func=cmd_sweep)


def _add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="build a self-contained HTML report (and a Rerun recording) from outputs")
    p.add_argument(
        "--in",
        dest="inputs",
        required=True,
        nargs="+",
        type=Path,
        metavar="DIR",
        help="evaluate or sweep output folder(s); the first one's policy gives the trajectories",
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="report folder (replaced when done)")
    p.add_argument(
        "--baselines",
        type=Path,
        default=BASELINES_DIR,
        metavar="DIR",
        help="committed baselines <experiment>.json for pass/fail (default: reports/baselines)",
    )
    p.add_argument("--no-recording", action="store_true", help="skip the Rerun recording")
    p.set_defaults(func=cmd_report)


def _add_regress_parser(sub) -> None:
    p = sub.add_parser("regress", help="the CI gate: fail when a transfer gap grew against its committed baseline")
    p.add_argument("--eval", required=True, nargs="+", type=Path, metavar="DIR", help="evaluate output folder(s)")
    p.add_argument("--baselines", type=Path, default=BASELINES_DIR, metavar="DIR", help="default: reports/baselines")
    p.add_argument(
        "--delta",
        type=float,
        default=DELTA,
        help=f"margin on the gap increase, normalised score (default {DELTA})",
    )
    p.add_argument("--summary", type=Path, metavar="FILE", help="also write the markdown summary here")
    p.add_argument(
        "--allow-new-targets",
        action="store_true",
        help="let a target that has no baseline yet pass with a note (default: it fails the gate)",
    )
    p.set_defaults(func=cmd_regress)


def _add_baseline_parser(sub) -> None:
    p = sub.add_parser(
        "baseline",
        help="rewrite the committed baselines from evaluate outputs (refused below the policy's train.success_threshold)",
    )
    p.add_argument("--eval", required=True, nargs="+", type=Path, metavar="DIR", help="evaluate output folder(s)")
    p.add_argument("--baselines", type=Path, default=BASELINES_DIR, metavar="DIR", help="default: reports/baselines")
    p.set_defaults(func=cmd_baseline)


def cmd_init_robot(args: argparse.Namespace) -> int:
    from pipeline.init_robot import init_robot
    from robots import RobotError

    feet = [f for f in args.feet.split(",") if f] if args.feet else None
    pose = {}
    for item in (i for i in (args.pose or "").split(",") if i):
        joint, _, value = item.partition("=")
        try:
            pose[joint.strip()] = float(value)
        except ValueError:
            raise RobotError(f"--pose: expected JOINT=VALUE, got {item!r}") from None
    floating = True if args.floating else None
    path, robot = init_robot(args.urdf, args.out, args.name, floating, feet, args.force, pose)
    print(f"wrote {path} ({robot.name}: {robot.n_joints} joints, PD; lines marked REVIEW are guesses)")
    if robot.reach is not None:
        print(
            f"reach: end effector '{robot.reach.link}', workspace {list(robot.reach.workspace_low_m)} .. "
            f"{list(robot.reach.workspace_high_m)} m"
        )
    if robot.feet:
        print(f"feet: {', '.join(robot.foot_names)}")
    print(
        f"next: python -m pipeline parity --robot {Path(args.out)}/; then a config with "
        f'[experiment] robot = "{robot.name}", robot_dir = "{args.out}"'
    )
    return 0


def _add_init_robot_parser(sub) -> None:
    p = sub.add_parser(
        "init-robot", help="write a first robot.toml (PD gains, end effector or feet, workspace) for your URDF"
    )
    p.add_argument(
        "--urdf", required=True, metavar="FILE", help="the robot's URDF, a path or package://pkg/path (copied into DIR)"
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="the robot's folder, e.g. my_robots/NAME/")
    p.add_argument("--name", help="robot name (default: DIR's name)")
    p.add_argument("--floating", action="store_true", help="a floating base (default: the URDF's own root joint says)")
    p.add_argument(
        "--feet",
        metavar="LINKS",
        help="floating base: foot links, comma-separated (default: leaf links with a sphere collision)",
    )
    p.add_argument(
        "--pose",
        metavar="J=V,...",
        help="default pose of these joints, rad or m (others: 0 kept off the limits); gains and workspace use it",
    )
    p.add_argument("--force", action="store_true", help="overwrite an existing DIR/robot.toml")
    p.set_defaults(func=cmd_init_robot)


def cmd_contract_check(args: argparse.Namespace) -> int:
    from pipeline.contract_check import format_table, table

    rows, claims = table(args.policy)
    print(format_table(rows, claims))
    failed = [r for r in rows if not r.ok]
    for row in failed:
        print(f"mismatch: {row.mismatch()}", file=sys.stderr)
    if failed:
        print(f"contract-check FAILED: {len(failed)} of {len(rows)} rows disagree", file=sys.stderr)
        return 1
    print(f"contract-check passed: {len(rows)} rows")
    return 0


def _add_contract_check_parser(sub) -> None:
    p = sub.add_parser(
        "contract-check",
        help="a policy's contract side by side with the robot as MuJoCo, PyBullet and Pinocchio load it (exit 1 on a mismatch)",
    )
    p.add_argument(
        "--policy",
        required=True,
        type=Path,
        metavar="DIR",
        help="a policy folder: ours (policy.json + policy.pt) or yours (policy.onnx or policy.pt + contract.toml)",
    )
    p.set_defaults(func=cmd_contract_check)


def cmd_record(args: argparse.Namespace) -> int:
    import robots
    from pipeline.stages.evaluate import load_profiles
    from pipeline.stages.record import record

    robot = robots.resolve(args.robot, args.urdf, args.repair)
    profiles = load_profiles(args.profiles)
    if args.profile not in profiles:
        raise ParamError(f"--profile: unknown profile {args.profile!r} (known: {', '.join(profiles)})")
    record(
        robot,
        profiles[args.profile],
        args.out,
        args.backend,
        args.runs,
        args.heldout,
        args.duration,
        args.seed,
        args.command,
    )
    runs = f"{args.runs} + {args.heldout} held-out runs"
    print(f"recorded {runs} of {robot.name} ({args.backend}, {args.profile}) -> {args.out}")
    return 0


def _add_record_parser(sub) -> None:
    p = sub.add_parser("record", help="log chirp/multisine excitation runs of a fixed-base robot (for calibrate)")
    _add_robot_args(p)
    p.add_argument("--profile", default="moderate", help="reality profile of the recorded world (default moderate)")
    p.add_argument("--profiles", type=Path, metavar="FILE", help="TOML with extra [[profile]] reality profiles")
    p.add_argument("--backend", default="proxy", choices=("proxy", "mujoco", "pybullet", "pinocchio"))
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output log folder (must not exist)")
    p.add_argument("--runs", type=int, default=4, help="training runs, chirp and multisine alternately (default 4)")
    p.add_argument("--heldout", type=int, default=2, help="held-out runs (default 2)")
    p.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds per run (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--command",
        choices=("torque", "position_target"),
        help="what the logged commands are (default the robot's actuator; torque on a PD robot bypasses its PD)",
    )
    p.set_defaults(func=cmd_record)


def cmd_calibrate(args: argparse.Namespace) -> int:
    import robots
    from pipeline.stages.calibrate import calibrate

    robot = robots.resolve(args.robot, args.urdf, args.repair)
    groups = tuple(g.strip() for g in args.fit.split(",") if g.strip())
    s = calibrate(
        robot,
        args.logs,
        args.out,
        groups,
        args.horizon,
        args.heldout_horizon,
        args.max_delay,
        args.iterations,
        args.threads,
    )
    print(f"fit {len(s['parameters'])} parameters in {s['fit_wall_s']:.0f} s; delay {s['delay_steps']} control steps")
    for row in s["parameters"]:
        ci = f"[{row['ci_low']:.4g}, {row['ci_high']:.4g}]" if row["identified"] else "[not identified]"
        truth = f"  truth {row['truth']:.4g}" if "truth" in row else ""
        print(f"  {row['key']:<40} {row['value']:.4g} {ci}{truth}")
    if "heldout" in s:
        h = s["heldout"]
        before, after = h["nominal"]["normalised"], h["calibrated"]["normalised"]
        print(f"held-out normalised RMSE: nominal {before:.3f} -> calibrated {after:.3f}")
    print(f"-> {args.out}")
    return 0


def _add_calibrate_parser(sub) -> None:
    from pipeline.calibration.fit import GROUPS

    p = sub.add_parser("calibrate", help="fit physical parameters (relative to nominal) to joint logs in MuJoCo")
    _add_robot_args(p)
    p.add_argument("--logs", required=True, type=Path, metavar="DIR", help="a log folder (log.json, train/, heldout/)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="output folder (must not exist)")
    p.add_argument("--fit", default=",".join(GROUPS), help=f"parameter groups, comma-separated ({', '.join(GROUPS)})")
    p.add_argument(
        "--horizon",
        type=float,
        metavar="S",
        help="multiple-shooting window (default 0.5 s; 0.2 s for torque logs of a PD robot)",
    )
    p.add_argument(
        "--heldout-horizon",
        type=float,
        metavar="S",
        help="held-out prediction window (default 1 s; 0.2 s for torque logs of a PD robot)",
    )
    p.add_argument("--max-delay", type=int, default=3, help="largest command delay tried, control steps (default 3)")
    p.add_argument("--iterations", type=int, default=20, help="Levenberg-Marquardt iterations at most (default 20)")
    p.add_argument(
        "--threads",
        type=int,
        default=0,
        help="MuJoCo batch threads of the fit (default 0: all cores)",
    )
    p.set_defaults(func=cmd_calibrate)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline",
        description="Sim-to-real transfer evaluation: train in MuJoCo, measure what survives in PyBullet and a Pinocchio reality proxy.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_robots_parser(sub)
    _add_init_robot_parser(sub)
    _add_parity_parser(sub)
    _add_conformance_parser(sub)
    _add_train_parser(sub)
    _add_evaluate_parser(sub)
    _add_sweep_parser(sub)
    _add_report_parser(sub)
    _add_regress_parser(sub)
    _add_baseline_parser(sub)
    _add_contract_check_parser(sub)
    _add_record_parser(sub)
    _add_calibrate_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
