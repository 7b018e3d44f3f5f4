"""A robot: its URDF (kinematics, inertia) plus the metadata every backend needs alike.

Metadata is data (``robot.toml`` beside the URDF): actuated joints by name, the actuator model
(joint torque, or PD with kp/kd computed at the physics rate), torque limits, default pose,
physics timestep and control decimation. A user's own URDF gets documented defaults.

Mimic joints (URDF ``<mimic>``) are derived coordinates, not part of the canonical state: ``joint_names``
holds the joints they follow, never them; they take no command and no pose (``Robot.mimic_joints``).
``[locked_joints]`` (joint = position, rad or m) freezes joints in the URDF layer
(``robots.urdf.lock_joints``): they become fixed joints there, before anything else reads the URDF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from robots.tomlfile import read_toml
from robots.urdf import RobotError, UrdfJoint, UrdfModel, floating_at, load_urdf, lock_joints

ACTUATOR_KINDS = ("torque", "pd")
DEFAULT_TIMESTEP_S = 0.002
DEFAULT_DECIMATION = 10
DEFAULT_TORQUE_LIMIT = 100.0
"""Used for a user URDF joint whose <limit effort> is missing or zero (N·m or N)."""
DEFAULT_GROUND_FRICTION = 1.0
"""Coulomb coefficient between feet and ground when robot.toml gives none (legged_gym's nominal)."""


@dataclass(frozen=True)
class Foot:
    """A contact point of a legged robot: a sphere collision on a leaf link."""

    link: str
    centre_m: tuple[float, float, float]
    """Sphere centre in the link frame."""
    radius_m: float


@dataclass(frozen=True)
class ReachSpec:
    """What a reach task needs of a fixed-base arm: robot.toml's ``[reach]`` table."""

    link: str
    """The end-effector link brought to the target (a link moved by the joints)."""
    point_m: tuple[float, float, float]
    """The reaching point in that link's frame (a tool-centre offset; default the link origin)."""
    workspace_low_m: tuple[float, float, float]
    """Lower corner of the target box, world (= base) frame; targets are drawn uniformly in the box."""
    workspace_high_m: tuple[float, float, float]
    """Upper corner of the target box; above workspace_low_m on every axis."""


@dataclass(frozen=True)
class Robot:
    """Everything engine-neutral about a robot. Arrays follow ``joint_names`` (canonical order)."""

    name: str
    urdf: UrdfModel
    joint_names: tuple[str, ...]
    """Canonical joint order: the movable joints in URDF document order. Backends map to it by name."""
    actuated: tuple[str, ...]
    """Actuated joints by name, a subset of joint_names in canonical order."""
    actuator_kind: str
    """'torque': commands are joint torques. 'pd': commands are position targets, held for the
    control period, with tau = kp (target - q) - kd qd computed at every physics step."""
    kp: tuple[float, ...]
    """PD stiffness per actuated joint (N·m/rad or N/m); zeros for torque robots."""
    kd: tuple[float, ...]
    """PD damping per actuated joint (N·m·s/rad or N·s/m); zeros for torque robots."""
    torque_limit: tuple[float, ...]
    """Symmetric limit per actuated joint (N·m or N); every backend clamps the command to it."""
    default_pose: tuple[float, ...]
    """Per joint (rad or m)."""
    timestep_s: float
    decimation: int
    """Physics steps per control step."""
    floating_base: bool = False
    """The root link (``base_link``) moves freely: a 6-dof base ahead of the joints (see
    ``pipeline.sim.base.BaseState`` for its conventions)."""
    feet: tuple[Foot, ...] = ()
    """Contact points against the ground, in robot.toml order; only floating-base robots have them."""
    ground_friction: float = DEFAULT_GROUND_FRICTION
    """Nominal Coulomb coefficient between the feet and the ground."""
    reach: ReachSpec | None = None
    """The reach task's end effector and workspace (robot.toml ``[reach]``); None: no reach task."""

    @property
    def base_link(self) -> str:
        return self.urdf.root_link

    @property
    def foot_names(self) -> tuple[str, ...]:
        return tuple(f.link for f in self.feet)

    @property
    def mass_kg(self) -> float:
        return float(sum(li.mass_kg for li in self.urdf.inertials))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def control_dt_s(self) -> float:
        return self.timestep_s * self.decimation

    @property
    def joints(self) -> tuple[UrdfJoint, ...]:
        by_name = {j.name: j for j in self.urdf.movable_joints}
        return tuple(by_name[n] for n in self.joint_names)

    @property
    def mimic_joints(self) -> tuple[UrdfJoint, ...]:
        """Joints that follow a joint of ``joint_names`` through a URDF <mimic>: derived coordinates,
        q = multiplier * q_ref + offset, outside the canonical state (every backend keeps the relation)."""
        return self.urdf.mimic_joints

    def mimic_positions(self, joint_pos: np.ndarray) -> np.ndarray:
        """(N, M) positions of ``mimic_joints`` that the relation gives for canonical positions (N, J)
        (velocities: the same with offset 0, ``mimic_velocities``)."""
        ref, mult, offset = self._mimic_map()
        return np.asarray(joint_pos)[:, ref] * mult + offset

    def mimic_velocities(self, joint_vel: np.ndarray) -> np.ndarray:
        """(N, M) velocities of ``mimic_joints`` for canonical velocities (N, J)."""
        ref, mult, _ = self._mimic_map()
        return np.asarray(joint_vel)[:, ref] * mult

    def _mimic_map(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per mimic joint: the canonical index of the joint it follows, its multiplier and offset."""
        mimics = [j.mimic for j in self.mimic_joints]
        return (
            np.array([self.joint_names.index(m.joint) for m in mimics], dtype=np.int64),
            np.array([m.multiplier for m in mimics], dtype=float),
            np.array([m.offset for m in mimics], dtype=float),
        )

    # Cached (the robot is immutable): every environment reset reads link_names, and walking the
    # tree per link cost 15 ms per Go1 reset, a second per control step when 512 episodes end together.
    @cached_property
    def link_names(self) -> tuple[str, ...]:
        """Links whose inertial parameters can be perturbed: those that carry mass and move."""
        moving = self.moving_links
        return tuple(li.name for li in self.urdf.inertials if li.name in moving)

    @cached_property
    def moving_links(self) -> frozenset[str]:
        children: dict[str, list[UrdfJoint]] = {}
        for j in self.urdf.joints:
            children.setdefault(j.parent, []).append(j)
        moving: set[str] = set()

        def walk(link: str, moves: bool) -> None:
            if moves:
                moving.add(link)
            for j in children.get(link, []):
                walk(j.child, moves or j.type != "fixed")

        walk(self.urdf.root_link, self.floating_base)  # a floating base moves, and all on it
        return frozenset(moving)

    @property
    def actuated_index(self) -> np.ndarray:
        """Indices of the actuated joints in canonical order."""
        return np.array([self.joint_names.index(n) for n in self.actuated], dtype=np.int64)

    def position_limits(self) -> tuple[np.ndarray, np.ndarray]:
        joints = self.joints
        return np.array([j.lower for j in joints]), np.array([j.upper for j in joints])


def _per_joint(table: dict, names: tuple[str, ...], key: str, where: str, default: float | None) -> tuple[float, ...]:
    unknown = set(table) - set(names)
    if unknown:
        raise RobotError(f"{where}: {key} names unknown joint(s): {', '.join(sorted(unknown))}")
    values = []
    for n in names:
        if n not in table and default is None:
            raise RobotError(f"{where}: {key} has no value for joint '{n}'")
        v = table.get(n, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise RobotError(f"{where}: {key}.{n} must be a finite number, got {v!r}")
        values.append(float(v))
    return tuple(values)


_META_KEYS = {
    "name",
    "urdf",
    "source",
    "timestep_s",
    "decimation",
    "actuator",
    "default_pose",
    "base",
    "feet",
    "ground",
    "reach",
    "repair_inertia",
    "locked_joints",
}
_ACTUATOR_KEYS = {"kind", "joints", "kp", "kd", "torque_limit"}


def build_robot(urdf: UrdfModel, meta: dict, where: str) -> Robot:
    """Combine a parsed URDF with a metadata table (already read from TOML), strictly."""
    actuator = _check_keys(meta, where)
    urdf = lock_joints(urdf, meta.get("locked_joints", {}), where)
    _check_mimics(urdf, meta, where)
    floating, feet, friction = _legged(urdf, meta, where)
    if floating:
        urdf = floating_at(urdf, tuple(f.link for f in feet))
    joint_names = tuple(j.name for j in urdf.movable_joints)
    by_name = {j.name: j for j in urdf.movable_joints}
    actuated, kind = _actuated_joints(actuator, joint_names, where)
    kp, kd = _pd_gains(actuator, actuated, kind, where)
    torque_limit = _torque_limits(actuator, actuated, by_name, where)
    default_pose = _default_pose(meta.get("default_pose", {}), joint_names, by_name, where)
    timestep, decimation = _timing(meta, where)
    return Robot(
        name=meta.get("name", urdf.name),
        urdf=urdf,
        joint_names=joint_names,
        actuated=actuated,
        actuator_kind=kind,
        kp=kp,
        kd=kd,
        torque_limit=torque_limit,
        default_pose=default_pose,
        timestep_s=float(timestep),
        decimation=decimation,
        floating_base=floating,
        feet=feet,
        ground_friction=friction,
        reach=_reach(urdf, meta, floating, where),
    )


def _legged(urdf: UrdfModel, meta: dict, where: str) -> tuple[bool, tuple[Foot, ...], float]:
    """(floating base, feet, ground friction) from [base], [feet] and [ground].

    ``[base] floating = true`` (or a floating root joint in the URDF) makes the root free. Feet are
    ``[feet] links``, or else every leaf link with a sphere collision; each must carry one.
    """
    for table, keys in (("base", {"floating"}), ("feet", {"links"}), ("ground", {"friction"})):
        value = meta.get(table, {})
        if not isinstance(value, dict) or set(value) - keys:
            raise RobotError(f"{where}: [{table}] takes only {', '.join(sorted(keys))}")
    floating = meta.get("base", {}).get("floating", urdf.floating_root)
    if not isinstance(floating, bool):
        raise RobotError(f"{where}: base.floating must be true or false, got {floating!r}")
    friction = meta.get("ground", {}).get("friction", DEFAULT_GROUND_FRICTION)
    if isinstance(friction, bool) or not isinstance(friction, (int, float)) or not 0 < friction < 10:
        raise RobotError(f"{where}: ground.friction must be a number in (0, 10), got {friction!r}")
    if not floating:
        if "feet" in meta:
            raise RobotError(f"{where}: [feet] needs a floating base ([base] floating = true)")
        return False, (), float(friction)
    parents = {j.parent for j in urdf.joints}
    links = meta.get("feet", {}).get("links")
    if links is None:
        links = [name for name in urdf.collision_spheres if name not in parents]
    elif not isinstance(links, list) or not all(isinstance(n, str) for n in links):
        raise RobotError(f"{where}: feet.links must be a list of link names")
    missing = [n for n in links if n not in urdf.collision_spheres]
    if missing:
        raise RobotError(f"{where}: foot link(s) {', '.join(missing)} carry no sphere collision")
    if not links:
        raise RobotError(
            f"{where}: a floating-base robot needs feet, and no leaf link has a sphere collision; "
            "name them with [feet] links (or --feet)"
        )
    feet = tuple(Foot(n, *urdf.collision_spheres[n]) for n in links)
    return True, feet, float(friction)


_REACH_KEYS = {"link", "point_m", "workspace_low_m", "workspace_high_m"}


def _reach(urdf: UrdfModel, meta: dict, floating: bool, where: str) -> ReachSpec | None:
    """The ``[reach]`` table, strictly: a link the joints move, an optional point on it, a target box."""
    table = meta.get("reach")
    if table is None:
        return None
    if not isinstance(table, dict) or set(table) - _REACH_KEYS or "link" not in table:
        raise RobotError(f"{where}: [reach] takes link (required), point_m, workspace_low_m, workspace_high_m")
    if floating:
        raise RobotError(f"{where}: [reach] needs a fixed base (the target box is in the world frame)")
    moved = {j.child for j in urdf.joints if j.type != "fixed"}
    children: dict[str, list[str]] = {}
    for j in urdf.joints:
        children.setdefault(j.parent, []).append(j.child)
    stack = list(moved)
    while stack:  # links fixed to a moving link move too
        for child in children.get(stack.pop(), []):
            if child not in moved:
                moved.add(child)
                stack.append(child)
    link = table["link"]
    links = {urdf.root_link, *(j.child for j in urdf.joints)}
    if link not in links:
        raise RobotError(f"{where}: reach.link names unknown link {link!r}")
    if link not in moved:
        raise RobotError(f"{where}: reach.link {link!r} is not moved by any joint")
    point = _vector3(table.get("point_m", [0.0, 0.0, 0.0]), "reach.point_m", where)
    if "workspace_low_m" not in table or "workspace_high_m" not in table:
        raise RobotError(f"{where}: [reach] needs workspace_low_m and workspace_high_m (the target box, m)")
    low = _vector3(table["workspace_low_m"], "reach.workspace_low_m", where)
    high = _vector3(table["workspace_high_m"], "reach.workspace_high_m", where)
    if not all(lo < hi for lo, hi in zip(low, high, strict=True)):
        raise RobotError(
            f"{where}: reach.workspace_low_m {list(low)} must be below workspace_high_m {list(high)} on every axis"
        )
    return ReachSpec(link, point, low, high)


def _vector3(value: object, key: str, where: str) -> tuple[float, float, float]:
    ok = isinstance(value, list) and len(value) == 3
    ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise RobotError(f"{where}: {key} must be a list of 3 finite numbers (m), got {value!r}")
    return tuple(float(v) for v in value)


def _check_mimics(urdf: UrdfModel, meta: dict, where: str) -> None:
    """Mimic joints are derived coordinates (``UrdfJoint.mimic``): not in ``joint_names``, never actuated,
    given no pose; naming one is one line that says whom it follows. No floating base with them yet (the
    floating-base step of the Pinocchio backend has no mimic path)."""
    mimics = {j.name: j.mimic.joint for j in urdf.mimic_joints}
    if not mimics:
        return
    actuator = meta.get("actuator", {})
    tables = {"actuator.joints": actuator.get("joints", [])}
    tables.update({f"actuator.{k}": actuator.get(k, {}) for k in ("kp", "kd", "torque_limit")})
    tables["default_pose"] = meta.get("default_pose", {})
    for key, names in tables.items():
        for name in names if isinstance(names, (list, dict)) else ():
            if name in mimics:
                raise RobotError(
                    f"{where}: {key} names '{name}', a mimic of '{mimics[name]}': it follows that joint and "
                    "takes no command or pose of its own"
                )
    if meta.get("base", {}).get("floating", urdf.floating_root) is True:
        raise RobotError(f"{where}: mimic joints ({', '.join(mimics)}) on a floating-base robot are not supported")


def _check_keys(meta: dict, where: str) -> dict:
    """Reject unknown top-level and [actuator] keys; return the [actuator] table ({} when absent)."""
    unknown = set(meta) - _META_KEYS
    if unknown:
        raise RobotError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}")
    actuator = meta.get("actuator", {})
    unknown = set(actuator) - _ACTUATOR_KEYS
    if unknown:
        raise RobotError(f"{where}: unknown key(s) actuator.{', actuator.'.join(sorted(unknown))}")
    return actuator


def _actuated_joints(actuator: dict, joint_names: tuple[str, ...], where: str) -> tuple[tuple[str, ...], str]:
    """(actuated joints in canonical order, actuator kind); every movable joint is torque-actuated by default."""
    actuated_list = actuator.get("joints", list(joint_names))
    bad = [n for n in actuated_list if n not in joint_names]
    if bad:
        raise RobotError(f"{where}: actuator.joints names unknown joint(s): {', '.join(bad)}")
    actuated = tuple(n for n in joint_names if n in actuated_list)
    kind = actuator.get("kind", "torque")
    if kind not in ACTUATOR_KINDS:
        raise RobotError(f"{where}: actuator.kind must be one of {ACTUATOR_KINDS}, got {kind!r}")
    return actuated, kind


def _pd_gains(
    actuator: dict, actuated: tuple[str, ...], kind: str, where: str
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(kp, kd) per actuated joint: required for a PD robot, zeros by default for a torque robot."""
    zeros = {n: 0.0 for n in actuated}
    kp = _per_joint(
        actuator.get("kp", zeros if kind == "torque" else {}),
        actuated,
        "actuator.kp",
        where,
        None,
    )
    kd = _per_joint(
        actuator.get("kd", zeros if kind == "torque" else {}),
        actuated,
        "actuator.kd",
        where,
        None,
    )
    if any(v < 0 for v in kp + kd):
        raise RobotError(f"{where}: actuator.kp and actuator.kd must be non-negative")
    return kp, kd


def _torque_limits(
    actuator: dict, actuated: tuple[str, ...], by_name: dict[str, UrdfJoint], where: str
) -> tuple[float, ...]:
    """Per actuated joint: the metadata's value, else the URDF effort, else DEFAULT_TORQUE_LIMIT."""
    urdf_limits = {
        n: by_name[n].effort_limit if math.isfinite(by_name[n].effort_limit) else DEFAULT_TORQUE_LIMIT for n in actuated
    }
    torque_limit = _per_joint(
        {**urdf_limits, **actuator.get("torque_limit", {})},
        actuated,
        "actuator.torque_limit",
        where,
        None,
    )
    if any(v <= 0 for v in torque_limit):
        raise RobotError(f"{where}: actuator.torque_limit must be positive")
    return torque_limit


def _default_pose(
    pose_table: dict, joint_names: tuple[str, ...], by_name: dict[str, UrdfJoint], where: str
) -> tuple[float, ...]:
    """Per joint: the given value (within the joint limits), else 0 kept away from the limits."""
    given = _per_joint(pose_table, joint_names, "default_pose", where, 0.0)
    default_pose = []
    for n, q in zip(joint_names, given, strict=True):
        j = by_name[n]
        if n in pose_table:
            if not j.lower <= q <= j.upper:
                raise RobotError(
                    f"{where}: default_pose.{n} = {q:g} is outside the joint limits [{j.lower:g}, {j.upper:g}]"
                )
        elif math.isfinite(j.lower):
            # Unspecified: 0, kept a tenth of the range away from the limits (a pose on a limit
            # would start every rollout against a limit constraint).
            margin = 0.1 * (j.upper - j.lower)
            q = float(np.clip(0.0, j.lower + margin, j.upper - margin))
        default_pose.append(q)
    return tuple(default_pose)


def _timing(meta: dict, where: str) -> tuple[float | int, int]:
    """(physics timestep in s, physics steps per control step), checked; the timestep as written."""
    timestep = meta.get("timestep_s", DEFAULT_TIMESTEP_S)
    decimation = meta.get("decimation", DEFAULT_DECIMATION)
    if not isinstance(timestep, (int, float)) or not 0 < timestep <= 0.1:
        raise RobotError(f"{where}: timestep_s must be in (0, 0.1] s, got {timestep!r}")
    if not isinstance(decimation, int) or isinstance(decimation, bool) or decimation < 1:
        raise RobotError(f"{where}: decimation must be a positive integer, got {decimation!r}")
    return timestep, decimation


def load_robot_dir(folder: Path, urdf: Path | None = None) -> Robot:
    """The robot in a registry folder: its robot.toml and the URDF it names (default <folder>.urdf),
    or ``urdf`` when given (a policy folder's copy, robot.urdf, whatever robot.toml names)."""
    meta_path = folder / "robot.toml"
    meta = read_toml(meta_path, RobotError, missing="missing robot metadata")
    repair = repair_inertia(meta, str(meta_path))
    urdf = load_urdf(urdf if urdf is not None else folder / meta.get("urdf", f"{folder.name}.urdf"), repair)
    return build_robot(urdf, meta, str(meta_path))


def repair_inertia(meta: dict, where: str) -> bool:
    """robot.toml's ``repair_inertia``: replace the URDF's defective inertias (robots.repair) instead of
    refusing the URDF; false by default."""
    value = meta.get("repair_inertia", False)
    if not isinstance(value, bool):
        raise RobotError(f"{where}: repair_inertia must be true or false, got {value!r}")
    return value


def robot_from_urdf(path: str | Path, meta: dict | None = None, repair: bool = False) -> Robot:
    """A user's URDF: every movable joint torque-actuated at its URDF effort limit, unless meta says otherwise.

    ``repair`` (or meta's ``repair_inertia``): replace defective inertias instead of refusing them."""
    urdf = load_urdf(path, repair or repair_inertia(meta or {}, str(path)))
    return build_robot(urdf, meta or {}, str(path))
