"""``init-robot``: a first robot.toml for a user's URDF, every guess marked ``# REVIEW:``.

``init_robot(urdf, out_dir)`` writes ``out_dir/robot.toml`` and a copy of the URDF
(``out_dir/<name>.urdf``), then loads the folder back as the pipeline will, so what it writes loads
as is. What it fills in, and the rule each value follows (also written beside it in the file):

- joints: every movable joint, PD-actuated, in URDF document order; limits as comments;
- PD gains from the joint-space inertia M(q0) at the default pose (Pinocchio), per joint
  kp = M_ii omega², kd = 2 zeta M_ii omega, with omega = ``OMEGA_RAD_S`` and zeta = ``ZETA``, kept
  below what the explicit damping of every backend tolerates at the timestep (timestep * kd / M_ii
  = 2 zeta omega timestep < ``MAX_DAMPING_STEP``); torque limits stay the URDF's efforts;
- default pose: 0, kept a tenth of the range away from the limits (robots.model's rule);
- a fixed-base arm: the end effector (the tip link of the longest chain of movable joints) and a
  reach workspace box sized by its reach R from the shoulder (the first moving link), placed like
  the Panda's hand-set box, which this rule reproduces to within 1 cm;
- a floating base: the feet (leaf links with a sphere collision, or ``feet``), the Go1's timing.

The URDF is copied, not referenced: the folder is then self-contained like a shipped robot's
(robots/<name>/), can be committed and edited (inertials, limits) without touching the package the
URDF came from, and a policy trained on it does not change when that package is upgraded. Mesh
names that resolve from anywhere (``package://`` URIs of an installed package or ROS_PACKAGE_PATH,
as example-robot-data's UR5) are kept as they are; a mesh that would not resolve from the copy (a
path relative to the original, a package found only through the original's parent folders) is
copied into ``out_dir/meshes/`` (robots.urdf_copy), so rendering finds every mesh it found before.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.sim.kinematics import PointKinematics
from pipeline.sim.reference import RigidBodyReference
from robots import Robot, RobotError
from robots.model import DEFAULT_DECIMATION, DEFAULT_TIMESTEP_S, build_robot, load_robot_dir
from robots.urdf import load_urdf, resolve_mesh_path
from robots.urdf_copy import copy_urdf

OMEGA_RAD_S = 20.0
"""PD bandwidth about each joint's own inertia (about 3 Hz): the Panda's hand-tuned shoulder and
elbow gains sit at 12-21 rad/s, and it stays well below a 50 Hz control rate."""
ZETA = 1.0
"""Damping ratio: critically damped about the joint's own inertia."""
MAX_DAMPING_STEP = 1.0
"""Bound on timestep * max eig(M^-1 Kd), the explicit damping's step with the full M (it diverges
past 2 and overshoots past 1). M_ii alone can hide it: with joints 1 and 3 of the Panda aligned at
its zero pose, the inertia joint 1 feels is 0.037 kg m^2 against M_11 = 0.25, and the margin is
1.07 at omega = 20 rad/s, so omega is lowered until the bound holds (the shipped Panda: 0.87)."""
FLOATING_TIMESTEP_S = 0.004
FLOATING_DECIMATION = 5
"""A floating base's timing: the Go1's (4 ms physics, 50 Hz control)."""
WORKSPACE_SAMPLES = 4096
"""Random configurations (within the joint limits, unlimited joints within +-pi) for the reach."""


@dataclass(frozen=True)
class Guess:
    """What init-robot fills in for one robot, before it is written out."""

    name: str
    urdf_file: str
    floating: bool
    robot: Robot
    """The robot as loaded with the guessed metadata."""
    kp: dict[str, float]
    kd: dict[str, float]
    omega_rad_s: float
    """The PD bandwidth used: OMEGA_RAD_S, or lower where the damping bound needs it."""
    damping_step: float
    """timestep * max eigenvalue of M^-1 Kd: the explicit-damping stability margin with the full M."""
    reach: dict | None
    """Fixed base: link, the reach R (m), the box corners; None for a floating base."""
    posed: tuple[str, ...] = ()
    """Joints whose default pose was given (--pose)."""


def _fmt(v: float) -> str:
    """A TOML float, four significant digits."""
    return repr(float(f"{v:.4g}"))


def _vec(v) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def pd_gains(robot: Robot, timestep_s: float) -> tuple[dict[str, float], dict[str, float], float, float]:
    """(kp, kd, omega, timestep * max eig(M^-1 Kd)) by the module's rule, M at the default pose."""
    mass = RigidBodyReference(robot).joint_inertia(np.array(robot.default_pose))
    m = np.diag(mass)
    # The damping step is linear in omega: with kd = 2 zeta M_ii omega it is omega * unit_step.
    unit_step = float(timestep_s * np.max(np.real(np.linalg.eigvals(np.linalg.solve(mass, np.diag(2 * ZETA * m))))))
    omega = min(OMEGA_RAD_S, MAX_DAMPING_STEP / unit_step)
    kp, kd = m * omega**2, 2 * ZETA * m * omega
    names = robot.joint_names
    gains = dict(zip(names, map(float, kp), strict=True)), dict(zip(names, map(float, kd), strict=True))
    return *gains, omega, omega * unit_step


def end_effector(robot: Robot) -> str:
    """The leaf link with the most movable joints between it and the root (ties: the one farthest
    from the root at the default pose, then the first in the URDF)."""
    joints = robot.urdf.joints
    parent_of = {j.child: j for j in joints}
    parents = {j.parent for j in joints}
    leaves = [j.child for j in joints if j.child not in parents]

    def depth(link: str) -> int:
        n = 0
        while link in parent_of:
            n += parent_of[link].type != "fixed"
            link = parent_of[link].parent
        return n

    deepest = max(map(depth, leaves), default=0)
    if deepest == 0:
        raise RobotError(f"{robot.name}: no link is moved by a joint; a reach task needs an arm")
    candidates = [link for link in leaves if depth(link) == deepest]
    q0 = np.array(robot.default_pose)[None]
    dist = [float(np.linalg.norm(PointKinematics(robot, link)(q0)[0])) for link in candidates]
    return candidates[int(np.argmax(np.round(dist, 6)))]


def reach_workspace(robot: Robot, link: str, rng: np.random.Generator) -> dict:
    """The reach box: R = the farthest the end effector gets from the shoulder s (the first moving
    link's origin) over random configurations; heading = the default pose's horizontal direction
    from s, snapped to the nearest world axis; the box spans 0.4-0.7 R along the heading, +-0.3 R
    across it and s_z - 0.1 R to s_z + 0.3 R in height (the Panda: R = 0.85 m, its own box)."""
    first = next(j for j in robot.urdf.joints if j.type != "fixed")
    q0 = np.array(robot.default_pose)
    shoulder = PointKinematics(robot, first.child)(q0[None])[0]
    lower, upper = robot.position_limits()
    lower, upper = np.maximum(lower, -math.pi), np.minimum(upper, math.pi)
    q = rng.uniform(lower, upper, (WORKSPACE_SAMPLES, robot.n_joints))
    ee = PointKinematics(robot, link)
    reach = float(np.max(np.linalg.norm(ee(q) - shoulder, axis=1)))
    heading = (ee(q0[None])[0] - shoulder)[:2]
    axis = int(np.argmax(np.abs(heading))) if np.linalg.norm(heading) > 1e-6 else 0
    sign = 1.0 if heading[axis] >= 0 else -1.0
    low, high = shoulder.copy(), shoulder.copy()
    along = sorted((shoulder[axis] + sign * 0.4 * reach, shoulder[axis] + sign * 0.7 * reach))
    low[axis], high[axis] = along
    low[1 - axis], high[1 - axis] = shoulder[1 - axis] - 0.3 * reach, shoulder[1 - axis] + 0.3 * reach
    low[2], high[2] = shoulder[2] - 0.1 * reach, shoulder[2] + 0.3 * reach
    return {"link": link, "reach_m": reach, "shoulder": shoulder, "low": low, "high": high}


def guess(
    urdf_path: Path,
    name: str,
    floating: bool | None = None,
    feet: list[str] | None = None,
    pose: dict[str, float] | None = None,
) -> Guess:
    """Everything init-robot writes, from the URDF alone (and ``pose``, the default pose of the
    joints it names: the gains and the workspace are computed there)."""
    urdf = load_urdf(urdf_path)
    floating = urdf.floating_root if floating is None else floating
    timestep = FLOATING_TIMESTEP_S if floating else DEFAULT_TIMESTEP_S
    decimation = FLOATING_DECIMATION if floating else DEFAULT_DECIMATION
    meta: dict = {"name": name, "timestep_s": timestep, "decimation": decimation, "base": {"floating": floating}}
    if feet:
        meta["feet"] = {"links": list(feet)}
    if pose:
        meta["default_pose"] = dict(pose)
    plain = build_robot(urdf, meta, str(urdf_path))
    if not plain.joint_names:
        raise RobotError(f"{urdf_path}: no movable joint to actuate")
    kp, kd, omega, step = pd_gains(plain, timestep)
    reach = None if floating else reach_workspace(plain, end_effector(plain), np.random.default_rng(0))
    return Guess(name, f"{name}.urdf", floating, plain, kp, kd, omega, step, reach, tuple(pose or ()))


def _joint_lines(robot: Robot) -> list[str]:
    """Comment lines: each joint's type, limits, effort and velocity limits, as the URDF gives them."""
    lines = ["# Joints (canonical order: URDF document order), as the URDF gives them:"]
    for j in robot.joints:
        unit = "m" if j.type == "prismatic" else "rad"
        force = "N" if j.type == "prismatic" else "N·m"
        lines.append(
            f"#   {j.name:<24} {j.type:<10} [{j.lower:.4g}, {j.upper:.4g}] {unit}, effort {j.effort_limit:.4g} {force}, "
            f"velocity {j.velocity_limit:.4g} {unit}/s"
        )
    return lines


def _table(values: dict[str, float]) -> str:
    return "{ " + ", ".join(f"{k} = {_fmt(v)}" for k, v in values.items()) + " }"


def render(g: Guess, source: Path | str) -> str:
    """The robot.toml text."""
    r = g.robot
    lines = [
        f"# {g.name}: written by `python -m pipeline init-robot --urdf {source}`.",
        "# Lines marked REVIEW are guesses: check them against the real robot before trusting a transfer gap.",
        f"name = {json.dumps(g.name)}",
        f"urdf = {json.dumps(g.urdf_file)}  # a copy of the URDF (meshes stay where they were)",
        f"source = {json.dumps(f'URDF: {source}')}",
        f"timestep_s = {_fmt(r.timestep_s)}",
        f"decimation = {r.decimation}  # control at {1 / r.control_dt_s:.4g} Hz",
        "",
        *_joint_lines(r),
        "",
    ]
    if g.floating:
        lines += [
            "[base]",
            "floating = true",
            "",
            "[feet]",
            "# REVIEW: the leaf links with a sphere collision (contact points against the ground).",
            f"links = [{', '.join(json.dumps(f.link) for f in r.feet)}]",
            "",
        ]
    lines += [
        "[actuator]",
        'kind = "pd"',
        "# REVIEW: PD gains from the joint-space inertia M(q0) at the default pose (Pinocchio): per joint",
        f"# kp = M_ii * omega^2, kd = 2 * zeta * M_ii * omega, omega = {g.omega_rad_s:.3g} rad/s, zeta = {_fmt(ZETA)}.",
        "# Damping is integrated explicitly in every backend: stable while timestep * kd / M_ii < 1; here",
        f"# 2 * zeta * omega * timestep = {2 * ZETA * g.omega_rad_s * r.timestep_s:.3g} for every joint, and with the full M",
        f"# timestep * max eig(M^-1 Kd) = {g.damping_step:.3g} (kept <= {_fmt(MAX_DAMPING_STEP)}: omega is lowered from "
        f"{_fmt(OMEGA_RAD_S)} rad/s where needed).",
        "# Use the real drives' gains if you know them.",
        f"kp = {_table(g.kp)}",
        f"kd = {_table(g.kd)}",
        "# Torque limits: the URDF efforts above; override per joint with torque_limit = { joint = N·m }.",
        "",
        "[default_pose]",
        "# REVIEW: where not given with --pose, 0 kept a tenth of the range away from the limits: set the",
        "# robot's home pose (rad or m) and rerun init-robot with --pose --force (the gains depend on it).",
        *(
            f"{n} = {q!r}" + ("  # --pose" if n in g.posed else "")
            for n, q in zip(r.joint_names, r.default_pose, strict=True)
        ),
    ]
    if g.reach is not None:
        w = g.reach
        lines += [
            "",
            "[reach]",
            "# REVIEW: end effector = the tip link of the longest chain of movable joints. Workspace: the",
            f"# reach R = {w['reach_m']:.3f} m from the shoulder {_vec(w['shoulder'])} (the first moving link) over",
            "# random configurations; the box spans 0.4-0.7 R in front (the default pose's heading), +-0.3 R",
            "# across, and shoulder height -0.1 R to +0.3 R (the rule that gives the Panda its hand-set box).",
            f"link = {json.dumps(w['link'])}",
            f"workspace_low_m = {_vec(w['low'])}",
            f"workspace_high_m = {_vec(w['high'])}",
        ]
    return "\n".join(lines) + "\n"


def _urdf_file(source: str) -> Path:
    if not source.startswith("package://"):
        return Path(source)
    found = resolve_mesh_path(source, Path.cwd())
    if found is None:
        raise RobotError(f"{source}: not found (searched ROS_PACKAGE_PATH, this folder's parents, installed packages)")
    return found


def init_robot(
    urdf: str | Path,
    out_dir: str | Path,
    name: str | None = None,
    floating: bool | None = None,
    feet: list[str] | None = None,
    force: bool = False,
    pose: dict[str, float] | None = None,
) -> tuple[Path, Robot]:
    """Write ``out_dir``/robot.toml and ``out_dir``/<name>.urdf; returns (robot.toml, the robot as
    the pipeline loads it). Refuses an existing robot.toml unless ``force``. ``urdf`` may be a
    ``package://pkg/path`` URI (found as mesh paths are: ROS_PACKAGE_PATH, the installed
    example-robot-data)."""
    source = str(urdf)
    urdf, out_dir = _urdf_file(source), Path(out_dir)
    name = name or out_dir.resolve().name
    if not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.-]*", name):
        raise RobotError(f"robot name {name!r}: use letters, digits, '_', '-' and '.' (it names the folder)")
    toml_path = out_dir / "robot.toml"
    if toml_path.exists() and not force:
        raise RobotError(f"{toml_path}: exists; pass --force to overwrite it")
    g = guess(urdf, name, floating, feet, pose)
    out_dir.mkdir(parents=True, exist_ok=True)
    copy_urdf(urdf, out_dir / g.urdf_file, mesh_dir=out_dir / "meshes")
    toml_path.write_text(render(g, source if source.startswith("package://") else urdf.resolve()))
    return toml_path, load_robot_dir(out_dir)
