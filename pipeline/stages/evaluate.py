"""Evaluate stage: one policy, through its saved contract, in worlds it was not trained in.

``evaluate(policy_dir, out_dir, ...)`` reads ``policy.pt`` + ``policy.json`` only (no rsl-rl), and
runs paired episodes — the same initial states, goals, noise draws and episode count — in:
the source (MuJoCo nominal), MuJoCo under the training DR distribution, PyBullet nominal, and the
Pinocchio reality proxy at each profile; plus per-parameter robustness sweeps in the proxy.

Outputs (written through a temporary folder): ``episodes.parquet`` (one row per episode),
``summary.json`` (per target: score and success with CIs, gap and ratio with CIs; robustness
curves with AUC and breaking point; open-loop replay errors), ``trajectories.parquet`` (the first
few paired episodes step by step in every domain: joint positions, actions, rewards),
``parity.json`` (the backend parity table for this robot, checked before any gap is reported),
``robot.urdf`` (for rendering) and ``manifest.json``. The report reads these files alone.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

import robots
from pipeline import metrics
from pipeline.artifacts import StageError, atomic_output, write_manifest
from pipeline.parity import parity_json, run_parity
from pipeline.policy_io import ContractError, PolicyContract
from pipeline.rollout import run_episodes, zero_action_policy
from pipeline.sim import JointState, make_simulator
from pipeline.tasks import make_task
from randomization import ParamError
from randomization.distributions import DomainRandomization, resolve
from randomization.profiles import PROFILES, ROBUSTNESS_GRID, RealityProfile

SOURCE = "mujoco"
TRAJECTORY_EPISODES = 3
"""Paired episodes per domain saved step by step, for overlays and recordings."""
DEFAULT_TARGETS = ("mujoco-dr", "pybullet", *(f"proxy-{name}" for name in PROFILES))


@dataclass(frozen=True)
class Domain:
    name: str
    backend: str
    randomization: DomainRandomization
    profile: RealityProfile | None = None
    parameter: str = ""
    severity: float = float("nan")

    def simulator(self, robot, n: int):
        return make_simulator(self.backend, robot, n, self.profile)

    @property
    def quantization(self) -> float:
        return self.profile.quantization if self.profile else 0.0

    @property
    def jitter(self) -> int:
        return self.profile.jitter_substeps if self.profile else 0


def load_policy(policy_dir: Path):
    """The TorchScript policy and its contract, or a ContractError naming what is wrong."""
    policy_dir = Path(policy_dir)
    contract = PolicyContract.load(policy_dir / "policy.json")
    path = policy_dir / "policy.pt"
    if not path.is_file():
        raise ContractError(f"{path}: no such policy file")
    try:
        model = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as exc:
        raise ContractError(
            f"{path}: cannot load the TorchScript policy (truncated or not a policy: {str(exc).splitlines()[0][:120]})"
        ) from None
    model.eval()
    try:
        with torch.inference_mode():
            out = model(torch.zeros(1, contract.obs_dim))
    except RuntimeError as exc:
        raise ContractError(
            f"{path}: the policy does not take {contract.obs_dim} observations ({str(exc).splitlines()[0][:120]})"
        ) from None
    if tuple(out.shape) != (1, contract.num_actions):
        raise ContractError(
            f"{path}: the policy gives {tuple(out.shape)[1:]} actions, the contract {contract.num_actions}"
        )

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

    return act, contract


def check_contract(contract: PolicyContract):
    """The robot and task the contract names, refusing any mismatch by name."""
    try:
        robot = robots.load(contract.robot)
    except robots.RobotError as exc:
        raise ContractError(f"policy.json: {exc}") from None
    contract.check_robot(robot)
    try:
        task = make_task(contract.task, robot)
    except ValueError as exc:
        raise ContractError(f"policy.json: {exc}") from None
    expected = task.contract()
    for field in dataclasses.fields(PolicyContract):
        if getattr(expected, field.name) != getattr(contract, field.name):
            raise ContractError(
                f"policy.json: {field.name} does not match task '{task.name}' "
                f"(policy: {getattr(contract, field.name)!r}, task: {getattr(expected, field.name)!r})"
            )
    return robot, task


def training_randomization(policy_dir: Path) -> DomainRandomization:
    path = Path(policy_dir) / "config.json"
    if not path.is_file():
        raise StageError(f"{path}: missing; the mujoco-dr target needs the training config")
    config = json.loads(path.read_text())
    return resolve(config["randomization"]["preset"], config["randomization"]["ranges"])


def load_profiles(path: Path | None) -> dict[str, RealityProfile]:
    """The built-in profiles plus user-defined ones from a TOML file of [[profile]] tables."""
    profiles = dict(PROFILES)
    if path is None:
        return profiles
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ParamError(f"{path}: no such profiles file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - {"profile"}
    if unknown:
        raise ParamError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; expected [[profile]] tables")
    for table in data.get("profile", []):
        profile = RealityProfile.from_dict(table, where=f"{path}: profile")
        profiles[profile.name] = profile
    return profiles


def make_domains(targets, policy_dir: Path, profiles: dict[str, RealityProfile]) -> list[Domain]:
    none = resolve("none")
    domains = [Domain(SOURCE, "mujoco", none)]
    for target in targets:
        if target == SOURCE:
            continue
        if target == "mujoco-dr":
            domains.append(Domain(target, "mujoco", training_randomization(policy_dir)))
        elif target == "pybullet":
            domains.append(Domain(target, "pybullet", none))
        elif target.startswith("proxy-") and target[len("proxy-") :] in profiles:
            profile = profiles[target[len("proxy-") :]]
            domains.append(Domain(target, "proxy", profile.randomization(), profile))
        else:
            choices = ["mujoco-dr", "pybullet", *(f"proxy-{p}" for p in profiles)]
            raise StageError(f"unknown target {target!r}; choose from {', '.join(choices)}")
    return domains


def sweep_domains() -> list[Domain]:
    nominal = PROFILES["nominal"]
    out = []
    for parameter, severities in ROBUSTNESS_GRID.items():
        for severity in severities:
            profile = dataclasses.replace(nominal.with_value(parameter, severity), name=f"{parameter}={severity:g}")
            out.append(
                Domain(f"sweep-{parameter}", "proxy", profile.randomization(), profile, parameter, float(severity))
            )
    return out


def replay_rms(task, robot, contract, start: JointState, actions: np.ndarray, backend: str, profile=None) -> float:
    """Open-loop replay of one recorded action sequence in MuJoCo and in ``backend``: RMS joint
    position difference (rad or m)."""
    trajectories = []
    for name, prof in ((SOURCE, None), (backend, profile)):
        sim = make_simulator(name, robot, 1, prof)
        sim.reset(start)
        traj = []
        for action in actions:
            sim.step(contract.command(action[None]))
            traj.append(sim.state().joint_pos[0])
        trajectories.append(np.array(traj))
        sim.close()
    return metrics.replay_error(*trajectories)


_WORKER: dict = {}


def _init_worker(policy_dir: str, set_threads: bool = True) -> None:
    if set_threads:
        torch.set_num_threads(1)  # one process per core: no thread oversubscription
    policy, contract = load_policy(Path(policy_dir))
    robot, task = check_contract(contract)
    _WORKER.update(policy=policy, robot=robot, task=task)


def _run_domain(domain: Domain, n: int, seed: int, record: bool) -> dict:
    robot, task = _WORKER["robot"], _WORKER["task"]
    sim = domain.simulator(robot, n)
    try:
        return run_episodes(
            task, sim, domain.randomization, seed, _WORKER["policy"], domain.quantization, domain.jitter, record=record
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


def _trajectory_rows(domain: Domain, results: dict, contract: PolicyContract, episodes: int) -> pd.DataFrame:
    """Long table: one row per (episode, control step) with ``q/<joint>``, ``a/<actuated>``, reward."""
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
            frame[f"q/{joint}"] = results["joint_pos"][:length, episode, j]
        for a, joint in enumerate(contract.actuated):
            frame[f"a/{joint}"] = results["actions"][:length, episode, a]
        frames.append(pd.DataFrame(frame))
    return pd.concat(frames, ignore_index=True)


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
) -> dict:
    policy_dir, out_dir = Path(policy_dir), Path(out_dir)
    if episodes < 1 or sweep_episodes < 1:
        raise StageError("--episodes and --sweep-episodes must be at least 1")
    _, contract = load_policy(policy_dir)
    robot, task = check_contract(contract)
    domains = make_domains(targets, policy_dir, load_profiles(profiles_file))
    sweep = sweep_domains() if sweeps else []
    if out_dir.exists():
        raise StageError(f"{out_dir} already exists; choose another --out or delete it")

    started = time.perf_counter()
    total = episodes * len(domains) + sweep_episodes * len(sweep)
    bar = tqdm(total=total, desc=f"evaluate {contract.task}", unit="ep", disable=not progress)
    max_return = float(task.episode_steps)
    zero = {}
    for n in {episodes, sweep_episodes}:
        baseline = run_episodes(
            task, make_simulator(SOURCE, robot, n), resolve("none"), seed, zero_action_policy(contract.num_actions)
        )
        zero[n] = baseline["return"]

    jobs = [(domain, sweep_episodes if domain.parameter else episodes) for domain in domains + sweep]
    frames, recorded, trajectories = [None] * len(jobs), None, [None] * len(domains)
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs)))

    def collect(k: int, results: dict) -> None:
        nonlocal recorded
        domain, n = jobs[k]
        if domain.name == SOURCE:
            recorded = (results["start"].take([0]), results["actions"][: results["length"][0], 0])
        if k < len(domains):
            trajectories[k] = _trajectory_rows(domain, results, contract, TRAJECTORY_EPISODES)
        scores = metrics.normalised_score(results["return"], zero[n], max_return)
        frames[k] = _episode_rows(domain, results, scores, seed)
        bar.set_postfix(done=domain.name if not domain.parameter else domain.profile.name)
        bar.update(n)

    # Domains are independent and each is seeded, so the table is the same for any worker count.
    if workers == 1:  # in this process (also what a sweep cell, itself a worker, uses)
        _init_worker(str(policy_dir), set_threads=False)
        for k, (domain, n) in enumerate(jobs):
            collect(k, _run_domain(domain, n, seed, not domain.parameter))
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(str(policy_dir),)) as pool:
            futures = {pool.submit(_run_domain, d, n, seed, not d.parameter): k for k, (d, n) in enumerate(jobs)}
            for future in as_completed(futures):
                collect(futures[future], future.result())
    bar.close()
    table = pd.concat(frames, ignore_index=True)

    rng = np.random.default_rng(seed)
    source = table[table["domain"] == SOURCE]
    config_path = policy_dir / "config.json"
    experiment = json.loads(config_path.read_text())["experiment"]["name"] if config_path.is_file() else contract.task
    summary = {
        "experiment": experiment,
        "policy": str(policy_dir),
        "task": contract.task,
        "robot": contract.robot,
        "episodes": episodes,
        "seed": seed,
        "source": {
            "domain": SOURCE,
            "mean_score": metrics.bootstrap_mean(source["normalised_score"].to_numpy(), rng).as_dict(),
            "success": metrics.wilson_interval(int(source["success"].sum()), len(source)).as_dict(),
        },
        "targets": {},
        "robustness": {},
        "replay_rms": {},
    }
    for domain in domains[1:]:
        summary["targets"][domain.name] = _target_summary(source, table[table["domain"] == domain.name], rng)
    for parameter, severities in ROBUSTNESS_GRID.items() if sweeps else ():
        rows = table[table["domain"] == f"sweep-{parameter}"]
        means = [float(rows[rows["severity"] == s]["normalised_score"].mean()) for s in severities]
        summary["robustness"][parameter] = {
            "severities": list(severities),
            "mean_scores": means,
            **metrics.robustness_summary(severities, means),
        }
    if recorded is not None:
        start, actions = recorded
        for backend, profile in (("pybullet", None), ("proxy", PROFILES["nominal"])):
            summary["replay_rms"][backend] = replay_rms(task, robot, contract, start, actions, backend, profile)

    # The interface is proved before a gap is reported: the parity table travels with the numbers.
    parity = parity_json(robot, run_parity(robot))
    summary["parity_passed"] = parity["passed"]

    with atomic_output(out_dir) as tmp:
        table.to_parquet(tmp / "episodes.parquet")
        pd.concat(trajectories, ignore_index=True).to_parquet(tmp / "trajectories.parquet")
        (tmp / "parity.json").write_text(json.dumps(parity, indent=2))
        if robot.urdf.path is not None:
            shutil.copyfile(robot.urdf.path, tmp / "robot.urdf")
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        write_manifest(
            tmp,
            seeds={"evaluation": seed},
            config={
                "targets": [d.name for d in domains],
                "episodes": episodes,
                "sweeps": sweeps,
                "sweep_episodes": sweep_episodes,
            },
            inputs={"policy": str(policy_dir)},
            timings={"wall_time_s": round(time.perf_counter() - started, 2)},
        )
    return summary
