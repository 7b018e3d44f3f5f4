"""Evaluate stage: one policy, through its saved contract, in worlds it was not trained in.

``evaluate(policy_dir, out_dir, ...)`` reads ``policy.pt`` + ``policy.json`` only (no rsl-rl), and
runs paired episodes (a policy with memory is driven by its contract's rule in every backend, reset
at every episode boundary) — the same initial states, goals, noise draws and episode count — in:
the source (MuJoCo nominal, or the calibrated nominal the policy was trained on), MuJoCo under the training DR distribution, PyBullet nominal, and the
Pinocchio reality proxy at each profile; plus per-parameter robustness sweeps in the proxy.

Outputs (written through a temporary folder): ``episodes.parquet`` (one row per episode),
``summary.json`` (per target: score and success with CIs, gap and ratio with CIs; robustness
curves with AUC and breaking point, and which sweep breaks first; open-loop replay errors; for a
task that declares evaluation metrics -- locomotion's falls, tracking errors, foot slip, energy per
metre -- their per-episode columns and per-domain values with CIs and paired differences),
``trajectories.parquet`` (the first few paired episodes step by step in every domain: joint
positions, actions, rewards),
``parity.json`` (the backend parity table for this robot, checked before any gap is reported),
``robot.urdf`` (for rendering) and ``manifest.json``. The report reads these files alone.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

import robots
from pipeline import metrics
from pipeline.artifacts import (
    SOURCE_DOMAIN,
    TRAIN_CONFIG,
    EvaluationSummary,
    StageError,
    action_column,
    atomic_output,
    experiment_name,
    joint_position_column,
    read_train_config,
    write_evaluation,
    write_manifest,
)
from pipeline.artifacts.evaluation import BASE_POSE_COLUMNS, foot_contact_column, foot_force_column, metric_column
from pipeline.config import resolve_randomization
from pipeline.contract_check import mismatches
from pipeline.env import NO_LOOP_TERMS
from pipeline.external_policy import is_external, load_external
from pipeline.parallel import run_jobs
from pipeline.policy_io import ContractError, Policy, PolicyContract, load_torchscript
from pipeline.rollout import run_episodes, zero_action_policy
from pipeline.sim import JointState, make_simulator
from pipeline.sim.parity import parity_json, run_parity
from pipeline.tasks import Task, make_task
from pipeline.tasks.base import EvaluationMetric
from randomization import ParamError, PhysicsParams
from randomization.distributions import DomainRandomization, resolve
from randomization.nominal import on_nominal
from randomization.profiles import LEGGED_ONLY_SWEEPS, PROFILES, ROBUSTNESS_GRID, LoopTerms, RealityProfile
from robots.registry import load_policy_robot
from robots.tomlfile import read_toml

TRAJECTORY_EPISODES = 3
"""Paired episodes per domain saved step by step, for overlays and recordings."""
DEFAULT_TARGETS = ("mujoco-dr", "pybullet", *(f"proxy-{name}" for name in PROFILES))
NO_RANDOMIZATION = resolve("none")


@dataclass(frozen=True)
class Domain:
    """One world an evaluation runs in: a backend, what each episode draws, and a fixed profile."""

    name: str
    backend: str
    randomization: DomainRandomization
    """Drawn per episode (the training DR for mujoco-dr; nothing elsewhere); for a policy trained on a
    calibrated nominal, source and mujoco-dr draw on it (``randomization.nominal.OnNominal``)."""
    profile: RealityProfile | None = None
    """The proxy's world: its physics and proxy terms go to the backend, its loop terms to the environment."""
    parameter: str = ""
    """For a robustness-sweep point: the profile key it pushes."""
    severity: float = float("nan")

    def simulator(self, robot: robots.Robot, n: int):
        return make_simulator(self.backend, robot, n, self.profile)

    @property
    def loop(self) -> LoopTerms:
        return self.profile.loop if self.profile else NO_LOOP_TERMS


@dataclass(frozen=True)
class Plan:
    """Everything an evaluation runs, checked before any episode: the policy, its robot and task, the domains."""

    policy_dir: Path
    contract: PolicyContract
    robot: robots.Robot
    task: Task
    domains: list[Domain]
    """The source first, then the targets."""
    sweep: list[Domain]
    """Robustness-sweep points."""
    episodes: int
    sweep_episodes: int
    seed: int
    parity: dict
    """The robot's backend parity table (parity.json), run before any episode."""
    omitted: dict[str, str]
    """Robustness sweeps left out because they cannot act on this robot: parameter -> why."""

    @property
    def parity_override(self) -> bool:
        """Parity failed and the caller asked for numbers anyway (--allow-parity-failure)."""
        return not self.parity["passed"]

    def jobs(self) -> list[tuple[Domain, int]]:
        return [(d, self.sweep_episodes if d.parameter else self.episodes) for d in self.domains + self.sweep]


@dataclass
class Results:
    """What the episodes gave: one table row per episode, trajectories, one recorded action sequence."""

    table: pd.DataFrame
    trajectories: pd.DataFrame
    recorded: tuple[JointState, np.ndarray] | None


def load_policy(policy_dir: Path) -> tuple[Policy, PolicyContract]:
    """The TorchScript policy (its memory driven as its contract says) and its contract, or a
    ContractError naming what is wrong: a network whose inputs, widths or recurrent state do not
    match the contract's memory is refused before any episode. A user's folder (policy.onnx or
    policy.pt + contract.toml, ``pipeline.external_policy``) gives its network driven through its
    contract, speaking the task's contract, which is returned: the evaluation runs in task units."""
    policy_dir = Path(policy_dir)
    if is_external(policy_dir):
        policy, task_contract, _ = load_external(policy_dir)
        return policy, task_contract
    contract = PolicyContract.load(policy_dir / "policy.json")
    return load_torchscript(policy_dir / "policy.pt", contract), contract


def check_contract(contract: PolicyContract, policy_dir: Path | None = None) -> tuple[robots.Robot, Task]:
    """The robot and task the contract names, refusing any mismatch by name. The robot is the policy
    folder's own copy (``robot/``, a robot outside robots/) when it has one, else the registered one."""
    try:
        robot = robots.load(contract.robot) if policy_dir is None else load_policy_robot(contract.robot, policy_dir)
    except robots.RobotError as exc:
        raise ContractError(f"policy.json: {exc}") from None
    contract.check_robot(robot)
    try:
        task = make_task(contract.task, robot)
    except ValueError as exc:
        raise ContractError(f"policy.json: {exc}") from None
    expected = task.contract()
    for field in dataclasses.fields(PolicyContract):
        if field.name == "memory":
            continue  # the policy's own, checked against its network by load_policy
        if getattr(expected, field.name) != getattr(contract, field.name):
            raise ContractError(
                f"policy.json: {field.name} does not match task '{task.name}' "
                f"(policy: {getattr(contract, field.name)!r}, task: {getattr(expected, field.name)!r})"
            )
    return robot, task


def refuse_contract_mismatch(policy_dir: Path) -> None:
    """contract-check first: a contract that disagrees with the robot as any engine loads it is refused
    in one line naming the mismatches (the table: ``python -m pipeline contract-check``)."""
    found = mismatches(policy_dir)
    if found:
        more = f" (and {len(found) - 3} more)" if len(found) > 3 else ""
        raise ContractError(
            f"{policy_dir}: contract-check fails: {'; '.join(found[:3])}{more}; "
            f"see `python -m pipeline contract-check --policy {policy_dir}`"
        )


def training_randomization(policy_dir: Path) -> DomainRandomization:
    config = read_train_config(policy_dir, required=False)
    if config is None:
        raise StageError(f"{Path(policy_dir) / TRAIN_CONFIG}: missing; the mujoco-dr target needs the training config")
    table, where = config.randomization, f"{Path(policy_dir) / TRAIN_CONFIG}: randomization"
    if "preset" in table:  # written before the config held resolved ranges: the TOML table's form
        return resolve_randomization(table, where)
    return DomainRandomization.from_dict(table, where=where)


def load_profiles(path: Path | None) -> dict[str, RealityProfile]:
    """The built-in profiles plus user-defined ones from a TOML file of [[profile]] tables."""
    profiles = dict(PROFILES)
    if path is None:
        return profiles
    data = read_toml(path, ParamError, missing="no such profiles file")
    unknown = set(data) - {"profile"}
    if unknown:
        raise ParamError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; expected [[profile]] tables")
    for table in data.get("profile", []):
        profile = RealityProfile.from_dict(table, where=f"{path}: profile")
        profiles[profile.name] = profile
    return profiles


def training_nominal(policy_dir: Path) -> PhysicsParams | None:
    """The calibrated nominal the policy was trained on (config.json's ``nominal``), or None."""
    config = read_train_config(policy_dir, required=False)
    section = config.sections.get("nominal") if config is not None else None
    if section is None:
        return None
    where = f"{Path(policy_dir) / TRAIN_CONFIG}: nominal"
    if not isinstance(section, dict) or not isinstance(section.get("params"), dict):
        raise StageError(f"{where}: expected {{path, params}}, got {section!r}")
    try:
        return PhysicsParams.from_dict(section["params"])
    except ParamError as exc:
        raise ParamError(f"{where}: {exc}") from None


def make_domains(targets, policy_dir: Path, profiles: dict[str, RealityProfile]) -> list[Domain]:
    """The source first, then the targets. A policy trained on a calibrated nominal has its source and
    mujoco-dr domains on that nominal (the world it was trained for: the gap is then how far the
    calibrated simulator's prediction is from the target); pybullet and the proxy profiles stay the
    fixed worlds they are, and the zero-action normaliser stays at the URDF nominal, so scores
    compare across policies."""
    nominal = training_nominal(policy_dir)
    domains = [Domain(SOURCE_DOMAIN, "mujoco", on_nominal(NO_RANDOMIZATION, nominal))]
    for target in targets:
        if target == SOURCE_DOMAIN:
            continue
        if target == "mujoco-dr":
            domains.append(Domain(target, "mujoco", on_nominal(training_randomization(policy_dir), nominal)))
        elif target == "pybullet":
            # At the URDF nominal even for a calibrated policy: PyBullet cannot express the armature
            # calibrate fits ("the pybullet backend cannot express joint_armature_delta").
            domains.append(Domain(target, "pybullet", NO_RANDOMIZATION))
        elif target.startswith("proxy-") and target[len("proxy-") :] in profiles:
            domains.append(Domain(target, "proxy", NO_RANDOMIZATION, profiles[target[len("proxy-") :]]))
        else:
            choices = ["mujoco-dr", "pybullet", *(f"proxy-{p}" for p in profiles)]
            raise StageError(f"unknown target {target!r}; choose from {', '.join(choices)}")
    return domains


def sweep_exclusions(robot: robots.Robot, contract: PolicyContract) -> dict[str, str]:
    """Robustness parameters that cannot act on this robot and task, with the reason: a sweep of
    one would draw a flat "robust" line that says nothing."""
    out = {}
    if robot.actuator_kind != "pd":
        out["pd_gain_error"] = f"'{robot.name}' is torque-driven: PD gains do not act on it"
    if not np.any(contract.noise_std() > 0):
        out["noise_scale"] = f"task '{contract.task}' declares no sensor noise to scale"
    if not (robot.floating_base and robot.feet):
        for parameter in LEGGED_ONLY_SWEEPS:
            out[parameter] = f"'{robot.name}' has no feet on the ground: {parameter} does not act on it"
    return out


def sweep_domains(omitted: dict[str, str] | None = None) -> list[Domain]:
    nominal = PROFILES["nominal"]
    out = []
    for parameter, severities in ROBUSTNESS_GRID.items():
        if parameter in (omitted or {}):
            continue
        for severity in severities:
            profile = dataclasses.replace(nominal.with_value(parameter, severity), name=f"{parameter}={severity:g}")
            out.append(Domain(f"sweep-{parameter}", "proxy", NO_RANDOMIZATION, profile, parameter, float(severity)))
    return out


def interface_check(robot: robots.Robot) -> dict:
    """parity.json: the backend parity table of a fixed-base robot, or for a legged one the contact
    conformance suite (``pipeline.sim.conformance``) in parity's row form, where a disagreement with
    a known physical cause (the engines' contact models) passes and an unexplained one fails."""
    if not robot.floating_base:
        return parity_json(robot, run_parity(robot))
    from pipeline.sim.conformance import run_conformance

    rows = [
        {
            "condition": "contact",
            "check": r.check,
            "pair": r.engine.split(" vs "),
            "error": float(r.measured),
            "tolerance": float(r.tolerance),
            "passed": r.status != "FAIL",
            "dropped": [],
            "note": r.reason + (f"; disagree: {r.cause}" if r.status == "disagree" else ""),
        }
        for r in run_conformance(robot)
    ]
    return {"robot": robot.name, "passed": all(r["passed"] for r in rows), "rows": rows}


def plan(
    policy_dir: Path,
    targets,
    episodes: int,
    seed: int,
    sweeps: bool,
    sweep_episodes: int,
    profiles_file: Path | None,
    allow_parity_failure: bool = False,
) -> Plan:
    """Check the inputs (policy, contract, targets, profiles), prove the interface (backend parity;
    a failure refuses the evaluation unless ``allow_parity_failure``), and list the domains to run."""
    policy_dir = Path(policy_dir)
    if episodes < 1 or sweep_episodes < 1:
        raise StageError("--episodes and --sweep-episodes must be at least 1")
    _, contract = load_policy(policy_dir)
    robot, task = check_contract(contract, policy_dir)
    refuse_contract_mismatch(policy_dir)
    if is_external(policy_dir) and targets is DEFAULT_TARGETS:
        # A user's policy has no training config, so no training DR for mujoco-dr to draw from.
        targets = tuple(t for t in targets if t != "mujoco-dr")
    domains = make_domains(targets, policy_dir, load_profiles(profiles_file))
    omitted = sweep_exclusions(robot, contract) if sweeps else {}
    sweep = sweep_domains(omitted) if sweeps else []
    parity = interface_check(robot)
    if not parity["passed"] and not allow_parity_failure:
        failed = [f"{r['condition']} {r['check']} {'-'.join(r['pair'])}" for r in parity["rows"] if not r["passed"]]
        raise StageError(
            f"backend parity fails for robot '{robot.name}' ({', '.join(failed)}): a gap would measure the "
            "interface, not the physics; see `python -m pipeline parity`, or pass --allow-parity-failure"
        )
    return Plan(policy_dir, contract, robot, task, domains, sweep, episodes, sweep_episodes, seed, parity, omitted)


# --- running episodes (in this process or on a pool: each domain is seeded, so results do not
# depend on where it ran)


def _single_thread() -> None:
    torch.set_num_threads(1)  # one process per core: no thread oversubscription


@cache
def _loaded(policy_dir: str) -> tuple[Policy, robots.Robot, Task]:
    """The policy, robot and task, loaded once per process."""
    policy, contract = load_policy(Path(policy_dir))
    return (policy, *check_contract(contract, Path(policy_dir)))


def _run_domain(policy_dir: str, domain: Domain, n: int, seed: int, record: bool) -> dict:
    policy, robot, task = _loaded(policy_dir)
    sim = domain.simulator(robot, n)
    try:
        return run_episodes(
            task, sim, domain.randomization, seed, policy, domain.loop, record=record, slow_metrics=True
        )
    finally:
        sim.close()


def _episode_rows(domain: Domain, results: dict, scores: np.ndarray, seed: int) -> pd.DataFrame:
    params = domain.profile.to_dict() if domain.profile else {}
    return pd.DataFrame(
        {
            "domain": domain.name,
            "backend": domain.backend,
            "profile": domain.profile.name if domain.profile else "",
            "parameter": domain.parameter,
            "severity": domain.severity,
            "parameters": json.dumps(params, sort_keys=True),
            "episode": np.arange(len(scores)),
            "seed": seed,
            "return": results["return"],
            "normalised_score": scores,
            "success": results["success"],
            "length": results["length"],
            "termination": results["termination"],
            "torque_saturation": results["torque_saturation"],
            "action_smoothness": results["action_smoothness"],
        }
    )


def _with_metrics(rows: pd.DataFrame, task: Task, results: dict) -> pd.DataFrame:
    """The episode rows plus one ``metric/<name>`` column per evaluation metric of the task (none for a
    task without any: fixed-base tasks' tables are what they were)."""
    values = task.episode_metrics(results)
    for spec in task.evaluation_metrics:
        rows[metric_column(spec.name)] = values[spec.name]
    return rows


def _trajectory_rows(
    domain: Domain, results: dict, contract: PolicyContract, episodes: int, feet: tuple[str, ...] = ()
) -> pd.DataFrame:
    """Long table: one row per (episode, control step) with ``q/<joint>``, ``a/<actuated>``, reward,
    and where ``results`` has them (a floating base) the base pose and each of ``feet``'s contacts
    (``pipeline.artifacts.evaluation.TRAJECTORY_COLUMNS``)."""
    frames = []
    for episode in range(min(episodes, len(results["length"]))):
        length = int(results["length"][episode])
        frame = {
            "domain": domain.name,
            "backend": domain.backend,
            "episode": episode,
            "step": np.arange(length),
            "time_s": (np.arange(length) + 1) * contract.control_dt_s,
            "reward": results["reward"][:length, episode],
        }
        for j, joint in enumerate(contract.joint_names):
            frame[joint_position_column(joint)] = results["joint_pos"][:length, episode, j]
        for a, joint in enumerate(contract.actuated):
            frame[action_column(joint)] = results["actions"][:length, episode, a]
        frame |= _floating_base_columns(results, episode, length, feet)
        frames.append(pd.DataFrame(frame))
    return pd.concat(frames, ignore_index=True)


def _floating_base_columns(results: dict, episode: int, length: int, feet: tuple[str, ...]) -> dict:
    """One episode's base pose and foot contact columns ({} without a floating base in ``results``)."""
    if "base_pos_w" not in results:
        return {}
    pose = np.concatenate([results["base_pos_w"], results["base_quat_wxyz"]], axis=2)[:length, episode]
    out = {column: pose[:, c] for c, column in enumerate(BASE_POSE_COLUMNS)}
    if "foot_force_n" in results:
        out |= {foot_force_column(f): results["foot_force_n"][:length, episode, i] for i, f in enumerate(feet)}
        out |= {foot_contact_column(f): results["foot_contact"][:length, episode, i] for i, f in enumerate(feet)}
    return out


def _zero_action_returns(plan: Plan) -> dict[int, np.ndarray]:
    """Per episode count: the zero-action policy's returns in the source (score 0 of each episode)."""
    zero = {}
    for n in {plan.episodes, plan.sweep_episodes}:
        baseline = run_episodes(
            plan.task,
            make_simulator(SOURCE_DOMAIN, plan.robot, n),
            NO_RANDOMIZATION,
            plan.seed,
            zero_action_policy(plan.contract.num_actions),
        )
        zero[n] = baseline["return"]
    return zero


def run(plan: Plan, workers: int | None = None, progress: bool = True) -> Results:
    """Every domain's paired episodes: the episode table, the trajectories, one recorded episode."""
    jobs = plan.jobs()
    _loaded.cache_clear()  # a policy file rewritten at the same path since the last evaluation
    bar = tqdm(total=sum(n for _, n in jobs), desc=f"evaluate {plan.contract.task}", unit="ep", disable=not progress)
    zero = _zero_action_returns(plan)
    max_return = float(plan.task.episode_steps)
    frames, trajectories, recorded = [None] * len(jobs), [None] * len(plan.domains), None
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))
    calls = [(str(plan.policy_dir), d, n, plan.seed, not d.parameter) for d, n in jobs]
    for k, results in run_jobs(_run_domain, calls, workers, initializer=_single_thread):
        domain, n = jobs[k]
        if domain.name == SOURCE_DOMAIN:
            recorded = (results["start"].take([0]), results["actions"][: results["length"][0], 0])
        if k < len(plan.domains):
            trajectories[k] = _trajectory_rows(
                domain, results, plan.contract, TRAJECTORY_EPISODES, plan.robot.foot_names
            )
        scores = metrics.normalised_score(results["return"], zero[n], max_return)
        frames[k] = _with_metrics(_episode_rows(domain, results, scores, plan.seed), plan.task, results)
        bar.set_postfix(done=domain.name if not domain.parameter else domain.profile.name)
        bar.update(n)
    bar.close()
    return Results(pd.concat(frames, ignore_index=True), pd.concat(trajectories, ignore_index=True), recorded)


# --- summarising


def replay_rms(task, robot, contract, start: JointState, actions: np.ndarray, backend: str, profile=None) -> float:
    """Open-loop replay of one recorded action sequence in MuJoCo and in ``backend``: RMS joint
    position difference (rad or m)."""
    trajectories = []
    for name, prof in ((SOURCE_DOMAIN, None), (backend, profile)):
        sim = make_simulator(name, robot, 1, prof)
        sim.reset(start)
        traj = []
        for action in actions:
            sim.step(contract.command(action[None]))
            traj.append(sim.state().joint_pos[0])
        trajectories.append(np.array(traj))
        sim.close()
    return metrics.replay_error(*trajectories)


def _target_summary(source: pd.DataFrame, target: pd.DataFrame, rng) -> dict:
    s, t = source["normalised_score"].to_numpy(), target["normalised_score"].to_numpy()
    mean = metrics.bootstrap_mean(t, rng)
    return {
        "episodes": len(t),
        "mean_score": mean.as_dict(),
        "success": metrics.wilson_interval(int(target["success"].sum()), len(t)).as_dict(),
        "gap": metrics.transfer_gap(s, t, rng).as_dict(),
        "ratio": metrics.transfer_ratio(s, t, rng).as_dict(),
        "success_drop": metrics.success_drop(source["success"].to_numpy(), target["success"].to_numpy(), rng),
        "diverged": int((target["termination"] == "diverged").sum()),
        "terminations": target["termination"].value_counts().to_dict(),
    }


def _values(rows: pd.DataFrame, name: str) -> np.ndarray:
    return rows[metric_column(name)].to_numpy(dtype=float)


def _ci(samples: np.ndarray) -> tuple[float, float]:
    """The percentile interval of bootstrap samples, NaN resamples (a ratio over no distance) left out."""
    finite = samples[np.isfinite(samples)]
    if not finite.size:
        return math.nan, math.nan
    alpha = (1.0 - metrics.CONFIDENCE) / 2.0
    return float(np.quantile(finite, alpha)), float(np.quantile(finite, 1.0 - alpha))


def _ratio_of_sums(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """sum(num) / sum(den) along the last axis (NaN where den sums to 0)."""
    total = den.sum(axis=-1)
    return np.where(total > 0, num.sum(axis=-1) / np.where(total > 0, total, 1.0), np.nan)


def _metric_value(spec: EvaluationMetric, rows: pd.DataFrame, rng) -> metrics.Estimate:
    """One domain's value of an evaluation metric with its CI, as its ``summary`` says."""
    if spec.summary == "share":
        flags = _values(rows, spec.name) > 0.5
        return metrics.wilson_interval(int(flags.sum()), flags.size)
    if spec.summary == "ratio":
        num, den = (_values(rows, k) for k in spec.ratio_of)
        idx = metrics.resample_indices(rng, num.size)
        return metrics.Estimate(float(_ratio_of_sums(num, den)), *_ci(_ratio_of_sums(num[idx], den[idx])))
    return metrics.bootstrap_mean(_values(rows, spec.name), rng)


def _metric_comparison(spec: EvaluationMetric, source: pd.DataFrame, target: pd.DataFrame, rng) -> dict:
    """A target's value of an evaluation metric and its paired difference from the source (target
    minus source; episodes resampled in pairs)."""
    value = _metric_value(spec, target, rng)
    if spec.summary == "ratio":
        numerator, denominator = spec.ratio_of
        ns, ds = _values(source, numerator), _values(source, denominator)
        nt, dt = _values(target, numerator), _values(target, denominator)
        idx = metrics.resample_indices(rng, nt.size)
        boot = _ratio_of_sums(nt[idx], dt[idx]) - _ratio_of_sums(ns[idx], ds[idx])
        observed = float(_ratio_of_sums(nt, dt) - _ratio_of_sums(ns, ds))
        difference = metrics.Estimate(observed, *_ci(boot))
    else:
        s, t = _values(source, spec.name), _values(target, spec.name)
        difference = metrics.paired_bootstrap(s, t, lambda a, b: np.mean(b) - np.mean(a), rng)
    return {"value": value.as_dict(), "difference": difference.as_dict()}


def _robustness(table: pd.DataFrame, rng: np.random.Generator) -> dict:
    """Per swept parameter: each point's mean score with a CI, the AUC, the breaking point with a CI."""
    curves = {}
    for parameter, severities in ROBUSTNESS_GRID.items():
        scores = _sweep_scores(table, parameter, severities)
        if scores is None:
            continue
        curves[parameter] = {"severities": list(severities), **metrics.robustness_curve(severities, scores, rng)}
    return curves


def _sweep_scores(table: pd.DataFrame, parameter: str, severities) -> list[np.ndarray] | None:
    """Per severity of a sweep: its episodes' normalised scores in episode order (None: not swept)."""
    rows = table[table["domain"] == f"sweep-{parameter}"]
    if rows.empty:
        return None
    return [rows[rows["severity"] == s].sort_values("episode")["normalised_score"].to_numpy() for s in severities]


FIRST_BREAK_STREAM = 1
"""Seeds the first-break bootstrap apart from the summary's generator: the other numbers stay as they were."""


def first_break(table: pd.DataFrame, curves: dict, seed: int) -> dict:
    """Which sweep breaks first (``pipeline.artifacts.evaluation.FirstBreak``): the smallest breaking
    point on each grid's own rescaled axis (``metrics._rescaled``: 0 nominal, 1 the last severity), a
    tie to the lower score at the break over nominal; and in how many bootstrap resamples of the
    sweep episodes it is first. Every sweep point runs the same paired episodes (same seed and
    count), so one resample of episode indices serves every sweep."""
    rng = np.random.default_rng([seed, FIRST_BREAK_STREAM])
    observed, boot, idx = {}, {}, None
    for parameter, curve in curves.items():
        scores = np.stack(_sweep_scores(table, parameter, curve["severities"]), axis=1)  # (episodes, points)
        axis = np.append(metrics._rescaled(np.asarray(curve["severities"], float)), np.inf)  # inf: no break
        idx = metrics.resample_indices(rng, scores.shape[0]) if idx is None else idx
        means = scores.mean(axis=0)
        k = int(metrics._breaking_index(means))
        drop = means[k] / means[0] if k < len(means) and means[0] != 0 else np.inf
        observed[parameter] = (float(axis[k]), float(drop))
        boot[parameter] = axis[metrics._breaking_index(scores[idx].mean(axis=1))]
    order = sorted(observed, key=lambda p: observed[p])
    rescaled = {p: (observed[p][0] if np.isfinite(observed[p][0]) else None) for p in order}
    if not order or rescaled[order[0]] is None:
        return {
            "parameter": None,
            "breaking_point": None,
            "rescaled_severity": None,
            "first_share": None,
            "rescaled": rescaled,
        }
    winner = order[0]
    others = [boot[p] for p in order[1:]]
    earliest = np.min(others, axis=0) if others else np.full_like(boot[winner], np.inf)
    first = np.isfinite(boot[winner]) & (boot[winner] <= earliest)
    return {
        "parameter": winner,
        "breaking_point": curves[winner]["breaking_point"],
        "rescaled_severity": rescaled[winner],
        "first_share": float(first.mean()),
        "rescaled": rescaled,
    }


def summarise(plan: Plan, results: Results) -> EvaluationSummary:
    """Per target: score and success with CIs, the gap and ratio with paired-bootstrap CIs; robustness
    curves; open-loop replay errors."""
    table = results.table
    config = read_train_config(plan.policy_dir, required=False)
    rng = np.random.default_rng(plan.seed)
    source = table[table["domain"] == SOURCE_DOMAIN]
    specs = plan.task.evaluation_metrics
    summary = {
        "experiment": experiment_name(config.experiment_name if config else None, plan.contract.task),
        "policy": str(plan.policy_dir),
        "task": plan.contract.task,
        "robot": plan.contract.robot,
        "episodes": plan.episodes,
        "seed": plan.seed,
        "source": {
            "domain": SOURCE_DOMAIN,
            "mean_score": metrics.bootstrap_mean(source["normalised_score"].to_numpy(), rng).as_dict(),
            "success": metrics.wilson_interval(int(source["success"].sum()), len(source)).as_dict(),
        },
        "targets": {d.name: _target_summary(source, table[table["domain"] == d.name], rng) for d in plan.domains[1:]},
        "robustness": _robustness(table, rng),
        "replay_rms": {},
    }
    if plan.omitted:
        summary["robustness_omitted"] = dict(plan.omitted)
    if summary["robustness"]:
        summary["first_break"] = first_break(table, summary["robustness"], plan.seed)
    if specs:  # drawn after every other number of ``rng``: those stay what they were without metrics
        summary["source"]["metrics"] = {m.name: _metric_value(m, source, rng).as_dict() for m in specs}
        for d in plan.domains[1:]:
            target = table[table["domain"] == d.name]
            summary["targets"][d.name]["metrics"] = {m.name: _metric_comparison(m, source, target, rng) for m in specs}
        summary["metric_definitions"] = {
            m.name: {"unit": m.unit, "definition": m.definition, "summary": m.summary} for m in specs
        }
    if results.recorded is not None:
        start, actions = results.recorded
        for backend, profile in (("pybullet", None), ("proxy", PROFILES["nominal"])):
            summary["replay_rms"][backend] = replay_rms(
                plan.task, plan.robot, plan.contract, start, actions, backend, profile
            )
    summary["parity_passed"] = plan.parity["passed"]
    if plan.parity_override:
        summary["parity_override"] = True
    return EvaluationSummary.from_dict(summary)


def write(plan: Plan, results: Results, summary: EvaluationSummary, out_dir: Path, wall_time_s: float) -> None:
    """The evaluate folder, through a temporary folder renamed at the end."""
    with atomic_output(out_dir) as tmp:
        write_evaluation(tmp, summary, results.table, results.trajectories, plan.parity)
        if plan.robot.urdf.path is not None:
            shutil.copyfile(plan.robot.urdf.path, tmp / "robot.urdf")
        write_manifest(
            tmp,
            seeds={"evaluation": plan.seed},
            config={
                "targets": [d.name for d in plan.domains],
                "episodes": plan.episodes,
                "sweeps": bool(plan.sweep),
                "sweep_episodes": plan.sweep_episodes,
            },
            inputs={"policy": str(plan.policy_dir)},
            timings={"wall_time_s": round(wall_time_s, 2)},
        )


def evaluate(
    policy_dir: Path,
    out_dir: Path,
    targets=DEFAULT_TARGETS,
    episodes: int = 100,
    seed: int = 0,
    sweeps: bool = True,
    sweep_episodes: int = 20,
    profiles_file: Path | None = None,
    progress: bool = True,
    workers: int | None = None,
    allow_parity_failure: bool = False,
) -> dict:
    """Evaluate the policy in ``policy_dir`` in every target into ``out_dir``; returns summary.json's content.

    The interface is proved before a gap is reported: the robot's backend parity runs first and a
    failure refuses the evaluation (StageError) unless ``allow_parity_failure``, which the summary
    records (``parity_override``) so that the report flags every row and the gate fails it."""
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise StageError(f"{out_dir} already exists; choose another --out or delete it")
    started = time.perf_counter()
    the_plan = plan(policy_dir, targets, episodes, seed, sweeps, sweep_episodes, profiles_file, allow_parity_failure)
    results = run(the_plan, workers, progress)
    summary = summarise(the_plan, results)
    write(the_plan, results, summary, out_dir, time.perf_counter() - started)
    return summary.to_file_dict()
