"""contract-check: a policy's contract side by side with the robot as each engine loads it.

Each engine (MuJoCo, PyBullet, Pinocchio) builds the robot for one environment; what it reads back
-- joint order, position limits, PD gains, torque limits, timestep, the default pose after a reset,
the observation the task gives on it -- is compared with what the contract states (or, where the
contract states nothing, with the robot description it assumes: robot.toml). Decimation and the
action mapping are the control loop's, the same in every engine: shown in each column all the same.
Every row that disagrees is a mismatch; ``evaluate`` runs this first and refuses a policy that has one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.policy_io import ContractError, PolicyContract
from pipeline.sim import BACKENDS, JointState, make_simulator

TOLERANCE = 1e-6
"""Absolute and relative tolerance of a numeric comparison (contracts imported from Isaac Lab carry float32 values)."""


@dataclass(frozen=True)
class Row:
    quantity: str
    contract: str
    engines: dict[str, str]
    ok: bool

    def mismatch(self) -> str:
        seen = ", ".join(f"{e} {v}" for e, v in self.engines.items())
        return f"{self.quantity}: contract {self.contract}, {seen}"


@dataclass(frozen=True)
class Claims:
    """What a contract says about the robot, by joint name (either kind of policy folder)."""

    source: str
    robot_name: str
    task_name: str
    joint_order: tuple[str, ...]
    timestep_s: float
    decimation: int
    actuator_kind: str
    default_pose: dict[str, float]
    position_limits: dict[str, tuple[float, float]]
    gains: dict[str, dict[str, float]]
    """'kp'/'kd'/'torque_limit' -> actuated joint -> value; only what the contract states."""
    command_range: dict[str, tuple[float, float]]
    """Actuated joint -> the commands its actions can reach (offset +- scale * clip)."""
    obs_dim: int
    input_dim: int


def _own_claims(policy_dir: Path) -> Claims:
    c = PolicyContract.load(policy_dir / "policy.json")
    limits = dict(zip(c.actuated, c.target_limits, strict=True)) if c.target_limits else {}
    return Claims(
        "policy.json",
        c.robot,
        c.task,
        c.joint_names,
        c.timestep_s,
        c.decimation,
        c.actuator_kind,
        dict(zip(c.joint_names, c.default_pose, strict=True)),
        limits,
        {},
        _command_range(c),
        c.obs_dim,
        c.input_dim,
    )


def _external_claims(policy_dir: Path) -> Claims:
    from pipeline.external_policy import MAPPINGS, read_contract

    ext = read_contract(policy_dir)
    c = ext.policy
    gains = {}
    for key in ("kp", "kd", "torque_limit"):
        if getattr(ext, key) is not None:
            gains[key] = dict(zip(c.actuated, getattr(ext, key), strict=True))
    limits = dict(zip(c.joint_names, ext.position_limits, strict=True)) if ext.position_limits else {}
    return Claims(
        "contract.toml",
        c.robot,
        c.task,
        ext.joint_order,
        c.timestep_s,
        c.decimation,
        MAPPINGS[ext.mapping],
        dict(zip(c.joint_names, c.default_pose, strict=True)),
        limits,
        gains,
        _command_range(c),
        c.obs_dim,
        ext.input_dim,
    )


def _command_range(c: PolicyContract) -> dict[str, tuple[float, float]]:
    return {
        n: (o - abs(s) * c.action_clip, o + abs(s) * c.action_clip)
        for n, s, o in zip(c.actuated, c.action_scale, c.action_offset, strict=True)
    }


def _close(a: float, b: float) -> bool:
    if math.isinf(a) or math.isinf(b):
        return a == b
    return abs(a - b) <= TOLERANCE * (1.0 + abs(b))


def _fmt(v) -> str:
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


# --- what each engine reads back


def _mujoco(sim, robot) -> dict:
    import mujoco

    m = sim.engine_model(0)
    names = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE]
    out = {"order": names, "dt": float(m.opt.timestep), "limits": {}, "kp": {}, "kd": {}, "torque_limit": {}}
    for name in robot.joint_names:
        j = m.joint(name).id
        out["limits"][name] = tuple(float(v) for v in m.jnt_range[j]) if m.jnt_limited[j] else (-math.inf, math.inf)
    for name in robot.actuated:
        a = m.actuator(name).id
        out["torque_limit"][name] = float(m.actuator_forcerange[a, 1])
        if robot.actuator_kind == "pd":
            out["kp"][name], out["kd"][name] = float(m.actuator_gainprm[a, 0]), -float(m.actuator_biasprm[a, 2])
    return out


def _pybullet(sim, robot) -> dict:
    c, body = sim.client, sim.bodies[0]
    info = {c.getJointInfo(body, j)[1].decode(): c.getJointInfo(body, j) for j in range(c.getNumJoints(body))}
    names = [n for n, i in info.items() if i[2] != 4]  # 4: JOINT_FIXED
    out = {"order": names, "dt": float(c.getPhysicsEngineParameters()["fixedTimeStep"]), "limits": {}}
    for name in robot.joint_names:
        lower, upper = info[name][8], info[name][9]
        out["limits"][name] = (
            (lower, upper) if lower <= upper else (-math.inf, math.inf)
        )  # PyBullet: lower > upper is none
    # PyBullet has no native PD actuators here: the backend computes them from its parameters.
    return out | _computed_gains(sim, robot)


def _pinocchio(sim, robot) -> dict:
    m = sim.engine_model(0)
    out = {"order": list(m.names[1:]), "dt": float(sim.dt * sim.refine), "limits": {}}
    for name in robot.joint_names:
        j = m.getJointId(name)
        if m.nqs[j] != 1:  # a continuous joint, (cos, sin): no limits
            out["limits"][name] = (-math.inf, math.inf)
            continue
        q = m.idx_qs[j]
        lower, upper = float(m.lowerPositionLimit[q]), float(m.upperPositionLimit[q])
        out["limits"][name] = tuple(v if abs(v) < 1e300 else math.copysign(math.inf, v) for v in (lower, upper))
    return out | _computed_gains(sim, robot)


def _computed_gains(sim, robot) -> dict:
    p = sim.params
    out = {"torque_limit": dict(zip(robot.actuated, map(float, p.torque_limit(robot)[0]), strict=True))}
    if robot.actuator_kind == "pd":
        out["kp"] = dict(zip(robot.actuated, map(float, p.kp(robot)[0]), strict=True))
        out["kd"] = dict(zip(robot.actuated, map(float, p.kd(robot)[0]), strict=True))
    return out


READERS = {"mujoco": _mujoco, "pybullet": _pybullet, "pinocchio": _pinocchio}


def read_engine(backend: str, robot, task, policy, history_length: int) -> dict:
    """One engine's view of the robot (1 environment), and the width of the network input and the
    actions the policy gives from the task's first observation on it."""
    from pipeline.env import TaskEnv
    from pipeline.policy_io import reset_memory
    from pipeline.sim.standing import stand_start
    from randomization.distributions import resolve

    sim = make_simulator(backend, robot, 1)
    try:
        out = READERS[backend](sim, robot)
        pose = np.array([robot.default_pose])
        # A legged robot's base stands on its feet (a floating-base state needs a base).
        base = stand_start(robot, 1).base if robot.floating_base else None
        sim.reset(JointState(pose, np.zeros_like(pose), base))
        out["default_pose"] = dict(zip(robot.joint_names, map(float, sim.state().joint_pos[0]), strict=True))
        obs, _ = TaskEnv(task, sim, resolve("none"), 0).observe()
        reset_memory(policy)
        network_input = getattr(policy, "network_input", None)  # an external policy builds its own input
        out["input_width"] = network_input(obs).shape[1] if network_input else obs.shape[1] * history_length
        reset_memory(policy)
        out["actions"] = np.asarray(policy(obs)).shape[1]
    finally:
        sim.close()
    return out


# --- the table


def _row(quantity: str, claimed, engines: dict[str, object], exact: bool = False) -> Row:
    if isinstance(claimed, tuple):
        ok = all(all(_close(a, b) for a, b in zip(claimed, v, strict=True)) for v in engines.values())
    elif exact or not isinstance(claimed, float):
        ok = all(v == claimed for v in engines.values())
    else:
        ok = all(_close(claimed, v) for v in engines.values())
    return Row(quantity, _fmt(claimed), {e: _fmt(v) for e, v in engines.items()}, ok)


def _joint_rows(claims: Claims, views: dict[str, dict]) -> list[Row]:
    rows = []
    for k, name in enumerate(claims.joint_order):
        found = {
            e: f"{name} (#{v['order'].index(name)})" if name in v["order"] else "missing" for e, v in views.items()
        }
        rows.append(Row(f"joint {k}", name, found, all(f != "missing" for f in found.values())))
    for name in claims.joint_order:
        rows.append(
            _row(
                f"default_pose {name}",
                claims.default_pose[name],
                {e: v["default_pose"][name] for e, v in views.items()},
            )
        )
    for name, limits in claims.position_limits.items():
        rows.append(_row(f"limits {name}", tuple(limits), {e: v["limits"][name] for e, v in views.items()}))
    return rows


def _actuator_rows(claims: Claims, robot, task_contract: PolicyContract, views: dict[str, dict]) -> list[Row]:
    rows = []
    for key in ("kp", "kd", "torque_limit"):
        if key in ("kp", "kd") and robot.actuator_kind != "pd":
            continue
        stated = claims.gains.get(key) or dict(zip(robot.actuated, getattr(robot, key), strict=True))
        label = "" if key in claims.gains else " (robot.toml)"
        for name in robot.actuated:
            rows.append(_row(f"{key} {name}{label}", float(stated[name]), {e: v[key][name] for e, v in views.items()}))
    task_range = _command_range(task_contract)
    for name in robot.actuated:
        lo, hi = claims.command_range[name]
        t_lo, t_hi = task_range[name]
        ok = (t_lo - TOLERANCE <= lo and hi <= t_hi + TOLERANCE) or not math.isfinite(hi - lo)
        note = "" if math.isfinite(hi - lo) else " (unbounded: clipped to the task's)"
        rows.append(Row(f"command range {name}{note}", _fmt((lo, hi)), dict.fromkeys(views, _fmt((t_lo, t_hi))), ok))
    return rows


def table(policy_dir: Path) -> tuple[list[Row], Claims]:
    """Every row of the side-by-side table for the policy folder (ours or a user's)."""
    from pipeline.external_policy import is_external
    from pipeline.stages.evaluate import load_policy
    from pipeline.tasks import make_task
    from robots import RobotError
    from robots.registry import load_policy_robot

    policy_dir = Path(policy_dir)
    claims = _external_claims(policy_dir) if is_external(policy_dir) else _own_claims(policy_dir)
    try:
        robot = load_policy_robot(claims.robot_name, policy_dir)
        task = make_task(claims.task_name, robot)
    except (RobotError, ValueError) as exc:
        raise ContractError(f"{policy_dir / claims.source}: {exc}") from None
    policy, _ = load_policy(policy_dir)
    history = claims.input_dim // max(claims.obs_dim, 1)
    views = {b: read_engine(b, robot, task, policy, history) for b in BACKENDS}
    rows = [
        _row("dt (s)", claims.timestep_s, {e: v["dt"] for e, v in views.items()}),
        _row("decimation", claims.decimation, dict.fromkeys(views, robot.decimation), exact=True),
        _row("actuator", claims.actuator_kind, dict.fromkeys(views, robot.actuator_kind), exact=True),
        *_joint_rows(claims, views),
        *_actuator_rows(claims, robot, task.contract(), views),
        _row("network input", claims.input_dim, {e: v["input_width"] for e, v in views.items()}, exact=True),
        _row("actions", len(robot.actuated), {e: v["actions"] for e, v in views.items()}, exact=True),
    ]
    return rows, claims


def format_table(rows: list[Row], claims: Claims) -> str:
    engines = list(rows[0].engines)
    header = ["quantity", claims.source, *engines, ""]
    lines = [[r.quantity, r.contract, *(r.engines[e] for e in engines), "" if r.ok else "MISMATCH"] for r in rows]
    widths = [max(len(x[i]) for x in [header, *lines]) for i in range(len(header))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(line, widths, strict=True)).rstrip() for line in [header, *lines]
    )


def mismatches(policy_dir: Path) -> list[str]:
    """One line per mismatching row (empty: the contract matches every engine)."""
    rows, _ = table(policy_dir)
    return [r.mismatch() for r in rows if not r.ok]
