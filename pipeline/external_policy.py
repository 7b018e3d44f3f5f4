"""Bring your own policy: an ONNX or TorchScript network and a contract its user writes in TOML.

A policy folder is ``policy.onnx`` (or ``policy.pt``, TorchScript) plus ``contract.toml``; ``python
-m pipeline evaluate --policy DIR`` evaluates it like one of ours. The network takes ``(N, D)``
float32 observations and returns ``(N, A)`` actions (ONNX: input ``obs``, output ``actions``, as
rsl-rl and Isaac Lab export them).

contract.toml (every key is checked: an unknown key, term or joint is one ContractError naming it)::

    version = 1
    robot = "panda"                 # a robot of the registry (python -m pipeline robots)
    task = "panda_reach"            # supplies the observation terms, the episodes and the score
    policy = "policy.onnx"          # optional: the network beside this file (default: the one there)

    [control]
    timestep_s = 0.002              # the physics step the policy was trained at
    decimation = 10                 # physics steps per control step

    [joints]
    names = ["panda_joint2", ...]   # every joint of the robot, in the policy's order
    default_pose = [...]            # rad or m, in that order
    position_limits = [[lo, hi], ...]   # optional, in that order (checked, never applied)

    [action]
    mapping = "pd_target"           # "pd_target": target = default + scale * a; "torque": torque = scale * a
    joints = [...]                  # optional: the actuated joints in the policy's action order
                                    # (default: those of [joints] names, in that order)
    scale = 0.5                     # one number, or one per action
    clip = 1.0                      # optional: |a| <= clip before the mapping (default: unbounded)
    kp = [...]                      # optional, PD only: stiffness per action joint (checked against the robot)
    kd = [...]                      # optional, PD only: damping per action joint
    torque_limit = [...]            # optional: per action joint (N m or N)

    [observation]
    history_length = 1              # optional: K >= 1 control steps the network sees
    history_layout = "stacked"      # "stacked": K whole observation vectors, oldest first (ours);
                                    # "per_term": each term's K values together, oldest first (Isaac Lab's)

    [[observation.term]]            # in the network's input order
    name = "joint_pos_rel"          # a term of the task (its raw value, noise included, in task units)
    scale = 1.0                     # optional: one number, or one per element (default 1)
    clip = [-10.0, 10.0]            # optional: raw-unit bounds, applied before the scale (Isaac Lab's order)
    joints = [...]                  # optional, joint-indexed terms only (JOINT_TERMS): which joints, in order

How it maps onto our ``PolicyContract`` (``ExternalContract.policy``): robot, task, joints,
actuation, episode length and target limits are the robot's and the task's (canonical order);
``timestep_s``/``decimation`` and ``default_pose`` are the contract's; each observation term is the
task's term with the contract's element selection (``ObsTerm.order``), bounds and scale (its noise is
the task's: sensor noise belongs to the world, not to the policy); ``action_order`` maps each action
to its joint; ``action_scale``/``action_offset`` follow the robot's actuated order, the offset being
the contract's default pose (PD) or 0 (torque). The joint reordering happens in the contract's
``assemble``/``command`` alone; our own policies are the identity case. The network is driven by
``ExternalPolicy``, which speaks the task's own observation and action units to the environment, so
that reward, success and every metric are the task's, whoever wrote the policy: a command beyond the
task's own command range is clipped to it (``contract-check`` reports a contract that can ask for one).

``import_isaaclab`` writes such a contract from Isaac Lab's ``IO_descriptors.yaml`` (the export of a
manager-based environment's action and observation terms, ``scripts/environments/export_io_descriptors.py``).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pipeline.policy_io import (
    UNBOUNDED,
    ContractError,
    ObservationHistory,
    ObsTerm,
    Policy,
    PolicyContract,
    load_onnx,
    load_torchscript,
)
from robots.tomlfile import read_toml

CONTRACT_FILE = "contract.toml"
NETWORK_FILES = ("policy.onnx", "policy.pt")
FORMAT_VERSION = 1
MAPPINGS = {"pd_target": "pd", "torque": "torque"}
"""The contract's action mapping -> the robot's actuator kind it needs."""
HISTORY_LAYOUTS = ("stacked", "per_term")
JOINT_TERMS = {"joint_pos_rel": "joints", "joint_vel": "joints", "joint_pos": "joints", "last_action": "actuated"}
"""Task terms indexed by joint, in the robot's canonical order: by every joint, or by the actuated
ones. Only these take a ``joints`` selection (and follow the policy's joint order)."""

_TOP = {"version", "robot", "task", "policy", "control", "joints", "action", "observation"}
_CONTROL = {"timestep_s", "decimation"}
_JOINTS = {"names", "default_pose", "position_limits"}
_ACTION = {"mapping", "joints", "scale", "clip", "kp", "kd", "torque_limit"}
_OBSERVATION = {"history_length", "history_layout", "term"}
_TERM = {"name", "scale", "clip", "joints"}


@dataclass(frozen=True)
class ExternalContract:
    """A user's contract.toml, checked against the robot and task it names."""

    path: Path
    network: Path
    """The network file (policy.onnx or policy.pt)."""
    policy: PolicyContract
    """The policy's I/O in our terms (see the module docstring)."""
    joint_order: tuple[str, ...]
    """Every joint, in the policy's order."""
    action_joints: tuple[str, ...]
    """The actuated joints, in the policy's action order."""
    mapping: str
    history_length: int
    history_layout: str
    kp: tuple[float, ...] | None
    """Per actuated joint in the robot's order (canonical), as the contract states them; None: not stated."""
    kd: tuple[float, ...] | None
    torque_limit: tuple[float, ...] | None
    position_limits: tuple[tuple[float, float], ...] | None
    """Per joint in canonical order; None: not stated."""

    @property
    def input_dim(self) -> int:
        return self.policy.obs_dim * self.history_length


# --- reading contract.toml


def _keys(table: object, allowed: set[str], where: str) -> dict:
    if not isinstance(table, dict):
        raise ContractError(f"{where}: expected a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ContractError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(allowed))})")
    return table


def _required(table: dict, key: str, where: str):
    if key not in table:
        raise ContractError(f"{where}.{key}: missing")
    return table[key]


def _number(value: object, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ContractError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ContractError(f"{where}: expected a positive number, got {value!r}")
    return float(value)


def _numbers(value: object, size: int, where: str, broadcast: bool = True) -> tuple[float, ...]:
    """One number (broadcast to ``size``) or a list of exactly ``size`` numbers."""
    if broadcast and not isinstance(value, list):
        return (_number(value, where),) * size
    if not isinstance(value, list) or len(value) != size:
        raise ContractError(f"{where}: expected {size} numbers, got {value!r}")
    return tuple(_number(v, f"{where}[{k}]") for k, v in enumerate(value))


def _names(value: object, known: tuple[str, ...], where: str, what: str = "joint") -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ContractError(f"{where}: expected a list of {what} names, got {value!r}")
    for name in value:
        if name not in known:
            raise ContractError(f"{where}: unknown {what} {name!r} (known: {', '.join(known)})")
    if len(set(value)) != len(value):
        twice = next(n for n in value if value.count(n) > 1)
        raise ContractError(f"{where}: {what} {twice!r} named twice")
    return tuple(value)


def _bounds(value: object, where: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise ContractError(f"{where}: expected [lower, upper], got {value!r}")
    lower, upper = (_number(v, f"{where}[{k}]") for k, v in enumerate(value))
    if lower > upper:
        raise ContractError(f"{where}: lower bound {lower} above upper bound {upper}")
    return lower, upper


def _robot_and_task(data: dict, where: str, policy_dir: Path):
    from pipeline.tasks import make_task
    from robots import RobotError
    from robots.registry import load_policy_robot

    robot_name, task_name = _required(data, "robot", where), _required(data, "task", where)
    try:
        robot = load_policy_robot(str(robot_name), policy_dir)
        task = make_task(str(task_name), robot)
    except (RobotError, ValueError) as exc:
        raise ContractError(f"{where}: {exc}") from None
    return robot, task


def _joint_section(data: dict, robot, where: str) -> tuple[tuple[str, ...], dict[str, float], dict | None]:
    """([joints] names in the policy's order, default pose by name, position limits by name or None)."""
    joints = _keys(_required(data, "joints", where), _JOINTS, f"{where}: joints")
    order = _names(_required(joints, "names", f"{where}: joints"), robot.joint_names, f"{where}: joints.names")
    missing = [n for n in robot.joint_names if n not in order]
    if missing:
        raise ContractError(f"{where}: joints.names misses joint {missing[0]!r} of robot '{robot.name}'")
    pose = _numbers(
        _required(joints, "default_pose", f"{where}: joints"), len(order), f"{where}: joints.default_pose", False
    )
    limits = None
    if "position_limits" in joints:
        raw = joints["position_limits"]
        if not isinstance(raw, list) or len(raw) != len(order):
            raise ContractError(f"{where}: joints.position_limits: expected {len(order)} [lower, upper] pairs")
        limits = {
            n: _bounds(v, f"{where}: joints.position_limits[{k}]")
            for k, (n, v) in enumerate(zip(order, raw, strict=True))
        }
    return order, dict(zip(order, pose, strict=True)), limits


def _action_section(data: dict, robot, order: tuple[str, ...], where: str) -> dict:
    action = _keys(_required(data, "action", where), _ACTION, f"{where}: action")
    at = f"{where}: action"
    mapping = _required(action, "mapping", at)
    if mapping not in MAPPINGS:
        raise ContractError(f"{at}.mapping: expected one of {', '.join(MAPPINGS)}, got {mapping!r}")
    default = [n for n in order if n in robot.actuated]
    joints = _names(action.get("joints", default), robot.actuated, f"{at}.joints", "actuated joint")
    if len(joints) != len(robot.actuated):
        missing = next(n for n in robot.actuated if n not in joints)
        raise ContractError(f"{at}.joints misses actuated joint {missing!r} of robot '{robot.name}'")
    n = len(joints)
    out = {"mapping": mapping, "joints": joints, "scale": _numbers(_required(action, "scale", at), n, f"{at}.scale")}
    out["clip"] = _number(action["clip"], f"{at}.clip", positive=True) if "clip" in action else math.inf
    for key in ("kp", "kd", "torque_limit"):
        out[key] = _numbers(action[key], n, f"{at}.{key}", False) if key in action else None
    if mapping != "pd_target" and (out["kp"] or out["kd"]):
        raise ContractError(f"{at}: kp and kd go with mapping 'pd_target', not {mapping!r}")
    return out


def _term_order(name: str, joints: object, robot, order: tuple[str, ...], action_joints, where: str):
    """The element selection of a task term: () for the identity."""
    index = JOINT_TERMS.get(name)
    if index is None:
        if joints is not None:
            raise ContractError(
                f"{where}.joints: term {name!r} is not indexed by joint (those are {', '.join(JOINT_TERMS)})"
            )
        return ()
    canonical = robot.joint_names if index == "joints" else robot.actuated
    default = [n for n in order if n in canonical] if index == "joints" else list(action_joints)
    chosen = _names(default if joints is None else joints, canonical, f"{where}.joints")
    selection = tuple(canonical.index(n) for n in chosen)
    return () if selection == tuple(range(len(canonical))) else selection


def _observation_section(data: dict, task, order, action_joints, where: str):
    obs = _keys(data.get("observation", {}), _OBSERVATION, f"{where}: observation")
    at = f"{where}: observation"
    history = obs.get("history_length", 1)
    if isinstance(history, bool) or not isinstance(history, int) or history < 1:
        raise ContractError(f"{at}.history_length: expected a positive integer, got {history!r}")
    layout = obs.get("history_layout", "stacked")
    if layout not in HISTORY_LAYOUTS:
        raise ContractError(f"{at}.history_layout: expected one of {', '.join(HISTORY_LAYOUTS)}, got {layout!r}")
    tables = obs.get("term")
    if not isinstance(tables, list) or not tables:
        raise ContractError(f"{at}: needs [[observation.term]] tables, in the network's input order")
    task_terms, robot, terms = {t.name: t for t in task.observation_terms()}, task.robot, []
    for k, table in enumerate(tables):
        tw = f"{at}.term[{k}]"
        table = _keys(table, _TERM, tw)
        name = _required(table, "name", tw)
        if name not in task_terms:
            raise ContractError(f"{tw}: unknown term {name!r} for task '{task.name}' (terms: {', '.join(task_terms)})")
        source = task_terms[name]
        selection = _term_order(name, table.get("joints"), robot, order, action_joints, tw)
        size = len(selection) if selection else source.size
        noise = tuple(np.asarray(source.noise_std)[list(selection)]) if selection else source.noise_std
        clip = _bounds(table["clip"], f"{tw}.clip") if "clip" in table else UNBOUNDED
        terms.append(
            ObsTerm(name, size, _numbers(table.get("scale", 1.0), size, f"{tw}.scale"), noise, clip, selection)
        )
    return tuple(terms), history, layout


def _network_file(data: dict, policy_dir: Path, where: str) -> Path:
    if "policy" in data:
        name = data["policy"]
        if not isinstance(name, str) or Path(name).name != name or not name.endswith((".onnx", ".pt")):
            raise ContractError(
                f"{where}.policy: expected a file name ending .onnx or .pt beside the contract, got {name!r}"
            )
        return policy_dir / name
    present = [policy_dir / n for n in NETWORK_FILES if (policy_dir / n).is_file()]
    if not present:
        raise ContractError(f"{where}: no {' or '.join(NETWORK_FILES)} beside it (or name one with policy = ...)")
    return present[0]


def read_contract(policy_dir: Path) -> ExternalContract:
    """The folder's contract.toml, strictly checked against the robot and task it names."""
    policy_dir = Path(policy_dir)
    path = policy_dir / CONTRACT_FILE
    where = str(path)
    data = _keys(read_toml(path, ContractError, missing="no such policy contract"), _TOP, where)
    if data.get("version") != FORMAT_VERSION:
        raise ContractError(f"{where}: version {data.get('version')!r}, this pipeline reads version {FORMAT_VERSION}")
    robot, task = _robot_and_task(data, where, policy_dir)
    control = _keys(_required(data, "control", where), _CONTROL, f"{where}: control")
    timestep = _number(_required(control, "timestep_s", f"{where}: control"), f"{where}: control.timestep_s", True)
    decimation = _required(control, "decimation", f"{where}: control")
    if isinstance(decimation, bool) or not isinstance(decimation, int) or decimation < 1:
        raise ContractError(f"{where}: control.decimation: expected a positive integer, got {decimation!r}")
    order, pose, limits = _joint_section(data, robot, where)
    action = _action_section(data, robot, order, where)
    observation, history, layout = _observation_section(data, task, order, action["joints"], where)
    policy = _policy_contract(task, timestep, decimation, pose, action, observation)
    return ExternalContract(
        path=path,
        network=_network_file(data, policy_dir, where),
        policy=policy,
        joint_order=order,
        action_joints=action["joints"],
        mapping=action["mapping"],
        history_length=history,
        history_layout=layout,
        kp=_canonical(action["kp"], action["joints"], robot.actuated),
        kd=_canonical(action["kd"], action["joints"], robot.actuated),
        torque_limit=_canonical(action["torque_limit"], action["joints"], robot.actuated),
        position_limits=None if limits is None else tuple(limits[n] for n in robot.joint_names),
    )


def _canonical(values, names: tuple[str, ...], canonical: tuple[str, ...]):
    """Values given per ``names`` (the policy's order), in ``canonical`` order; None stays None."""
    if values is None:
        return None
    by_name = dict(zip(names, values, strict=True))
    return tuple(by_name[n] for n in canonical)


def _policy_contract(task, timestep: float, decimation: int, pose: dict, action: dict, observation) -> PolicyContract:
    """The contract in our terms (see the module docstring): canonical order, reordering in action_order."""
    robot, base = task.robot, task.contract()
    scale = _canonical(action["scale"], action["joints"], robot.actuated)
    offset = tuple(pose[n] for n in robot.actuated) if action["mapping"] == "pd_target" else (0.0,) * len(scale)
    order = tuple(robot.actuated.index(n) for n in action["joints"])
    return replace(
        base,
        timestep_s=timestep,
        decimation=decimation,
        default_pose=tuple(pose[n] for n in robot.joint_names),
        observation=observation,
        action_scale=scale,
        action_offset=offset,
        action_clip=action["clip"],
        action_order=() if order == tuple(range(len(order))) else order,
    )


# --- driving the network


class ExternalPolicy:
    """An external network driven through its contract, speaking the task's units to the environment.

    Called with the task's ``(N, obs_dim)`` observations (noise included, task scales), it recovers
    the raw terms, assembles the network's input with the external contract (its terms, joint order,
    bounds, scales, history), and returns the task-unit actions whose commands are the network's:
    a = (command - task offset) / task scale, before the target limits (the environment applies them). The network's own last action feeds its ``last_action``
    term. ``reset(ids)`` at episode boundaries (``policy_io.reset_memory``) forgets those environments."""

    def __init__(self, network: Policy, contract: ExternalContract, task_contract: PolicyContract):
        self.network, self.external, self.task_contract = network, contract, task_contract
        self.contract = contract.policy
        scale = task_contract.scale()
        if np.any(scale == 0) or np.any(np.asarray(task_contract.action_scale) == 0):
            raise ContractError(f"task '{task_contract.task}' has a zero scale: its raw terms cannot be recovered")
        self._task_scale = scale
        bounds = np.cumsum([0, *(t.size for t in task_contract.observation)])
        self._slices = {t.name: slice(bounds[k], bounds[k + 1]) for k, t in enumerate(task_contract.observation)}
        k = contract.history_length
        self._history = ObservationHistory(k) if k > 1 else None
        self._columns = (
            _per_term_columns(self.contract.observation, k) if k > 1 and contract.history_layout == "per_term" else None
        )
        self._inverse = np.argsort(self.contract.action_order) if self.contract.action_order else None
        self._last: np.ndarray | None = None
        """(N, A) the network's last (clipped) action, in the robot's actuated order."""
        # The environment clips PD targets to the same (the task's) target limits: clipping them here
        # too would hand it a task action that is not the network's, where a limit binds.
        self._unlimited = replace(self.contract, target_limits=())

    def reset(self, ids: np.ndarray | None = None) -> None:
        if self._history is not None:
            self._history.reset(ids)
        if ids is None:
            self._last = None
        elif self._last is not None:
            self._last[np.asarray(ids, dtype=np.int64)] = 0.0

    def network_input(self, obs: np.ndarray) -> np.ndarray:
        """The (N, input_dim) input the network gets for the task's observations (advances the history)."""
        obs = np.asarray(obs, dtype=np.float64)
        if self._last is None:
            self._last = np.zeros((obs.shape[0], self.contract.num_actions))
        raw = obs / self._task_scale
        terms = {name: raw[:, s] for name, s in self._slices.items()}
        if "last_action" in terms:
            terms["last_action"] = self._last
        x = self.contract.assemble(terms)
        if self._history is not None:
            x = self._history.push(x)
            if self._columns is not None:
                x = x[:, self._columns]
        return x

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = np.asarray(self.network(self.network_input(obs)), dtype=np.float64)
        clipped = np.clip(action, -self.contract.action_clip, self.contract.action_clip)
        self._last = clipped[:, self._inverse] if self._inverse is not None else clipped
        command = self._unlimited.command(action)
        task = self.task_contract
        return (command - np.asarray(task.action_offset)) / np.asarray(task.action_scale)


def _per_term_columns(terms: tuple[ObsTerm, ...], k: int) -> np.ndarray:
    """Columns of a stacked history (K whole vectors, oldest first) in Isaac Lab's per-term layout:
    each term's K values together, oldest first, terms in order."""
    dim = sum(t.size for t in terms)
    columns, start = [], 0
    for t in terms:
        for step in range(k):
            columns.extend(range(step * dim + start, step * dim + start + t.size))
        start += t.size
    return np.array(columns, dtype=np.int64)


def load_network(contract: ExternalContract) -> Policy:
    """The network as a memoryless numpy function of its (N, input_dim) input, probed once: a width
    or action count that does not fit the contract is a ContractError naming the file."""
    probe = contract.policy
    if contract.history_length > 1:
        width = contract.input_dim
        probe = replace(probe, observation=(ObsTerm("input", width, (1.0,) * width, (0.0,) * width),))
    if contract.network.suffix == ".onnx":
        return load_onnx(contract.network, probe)
    return load_torchscript(contract.network, probe)


def load_external(policy_dir: Path) -> tuple[ExternalPolicy, PolicyContract, ExternalContract]:
    """(the policy in task units, the task's contract it speaks, the external contract)."""
    from pipeline.tasks import make_task
    from robots.registry import load_policy_robot

    contract = read_contract(policy_dir)
    task = make_task(contract.policy.task, load_policy_robot(contract.policy.robot, policy_dir))
    task_contract = task.contract()
    return ExternalPolicy(load_network(contract), contract, task_contract), task_contract, contract


def is_external(policy_dir: Path) -> bool:
    """A user's folder (contract.toml) rather than one of ours (policy.json); both is refused."""
    policy_dir = Path(policy_dir)
    external = (policy_dir / CONTRACT_FILE).is_file()
    if external and (policy_dir / "policy.json").is_file():
        raise ContractError(
            f"{policy_dir}: holds both policy.json and {CONTRACT_FILE}; keep the one that describes the policy"
        )
    return external


# --- importing Isaac Lab's IO_descriptors.yaml

ISAACLAB_ACTIONS = {"JointPositionAction": "pd_target", "JointEffortAction": "torque"}
"""Isaac Lab action terms (``full_path``'s class) this pipeline can drive, and their mapping."""
ISAACLAB_TERMS = {"joint_vel_rel": "joint_vel"}
"""Isaac Lab observation terms whose value is one of our task terms under another name (joint_vel_rel
is v - default velocity: our joint_vel where its offsets are zero, which the import checks)."""
_FLOAT32 = 1e-6
"""Isaac Lab writes float32 values: tolerance for comparing them to our float64 ones."""


def _yaml(path: Path) -> dict:
    try:
        import yaml
    except ImportError:
        raise ContractError("importing IO_descriptors.yaml needs PyYAML (pip install pyyaml)") from None
    try:
        data = yaml.safe_load(Path(path).read_text())
    except FileNotFoundError:
        raise ContractError(f"{path}: no such file") from None
    except yaml.YAMLError as exc:
        raise ContractError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or not {"actions", "observations", "articulations", "scene"} <= set(data):
        raise ContractError(
            f"{path}: not an Isaac Lab IO descriptor (needs actions, observations, articulations, scene)"
        )
    return data


def _articulation(data: dict, robot, where: str) -> dict:
    arts = data["articulations"]
    if not isinstance(arts, dict) or len(arts) != 1:
        raise ContractError(f"{where}: articulations: expected exactly one, got {list(arts or {})}")
    name, art = next(iter(arts.items()))
    at = f"{where}: articulations.{name}"
    names = _names(art.get("joint_names"), robot.joint_names, f"{at}.joint_names")
    missing = [n for n in robot.joint_names if n not in names]
    if missing:
        raise ContractError(f"{at}.joint_names misses joint {missing[0]!r} of robot '{robot.name}'")
    out = {"names": names}
    for key in ("default_joint_pos", "default_joint_stiffness", "default_joint_damping"):
        out[key] = dict(zip(names, _numbers(art.get(key), len(names), f"{at}.{key}", False), strict=True))
    limits = art.get("default_joint_pos_limits")
    if limits is not None:
        if not isinstance(limits, list) or len(limits) != len(names):
            raise ContractError(f"{at}.default_joint_pos_limits: expected {len(names)} [lower, upper] pairs")
        out["limits"] = {
            n: _bounds(v, f"{at}.default_joint_pos_limits[{k}]")
            for k, (n, v) in enumerate(zip(names, limits, strict=True))
        }
    return out


def _isaac_action(data: dict, robot, art: dict, where: str) -> dict:
    terms = data["actions"]
    if not isinstance(terms, list) or len(terms) != 1:
        raise ContractError(f"{where}: actions: expected one action term, got {len(terms or [])}")
    term, at = terms[0], f"{where}: actions[0]"
    kind = str(term.get("full_path", "")).rsplit(".", 1)[-1]
    if kind not in ISAACLAB_ACTIONS:
        raise ContractError(
            f"{at}: action term {term.get('full_path')!r} is not supported (supported: {', '.join(ISAACLAB_ACTIONS)})"
        )
    if term.get("clip") is not None:
        raise ContractError(
            f"{at}.clip: Isaac Lab clips the processed action; this pipeline clips the raw one: not supported"
        )
    joints = _names(term.get("joint_names"), robot.actuated, f"{at}.joint_names", "actuated joint")
    if len(joints) != len(robot.actuated):
        raise ContractError(
            f"{at}.joint_names: expected the robot's {len(robot.actuated)} actuated joints, got {len(joints)}"
        )
    offset = _numbers(term.get("offset", 0.0), len(joints), f"{at}.offset")
    mapping = ISAACLAB_ACTIONS[kind]
    expected = [art["default_joint_pos"][n] if mapping == "pd_target" else 0.0 for n in joints]
    for name, got, want in zip(joints, offset, expected, strict=True):
        if abs(got - want) > _FLOAT32:
            raise ContractError(
                f"{at}.offset: {got} for {name!r}, the contract's mapping needs {want} (the default pose)"
            )
    scale = term.get("scale")
    return {"mapping": mapping, "joints": joints, "scale": _numbers(scale, len(joints), f"{at}.scale")}


def _isaac_term(term: dict, task_terms: dict, art: dict, action_joints, where: str) -> dict:
    name = term.get("name")
    ours = ISAACLAB_TERMS.get(name, name)
    if ours not in task_terms:
        raise ContractError(
            f"{where}: term {name!r} ({term.get('full_path')}) has no counterpart in the task (terms: {', '.join(task_terms)})"
        )
    if (term.get("extras") or {}).get("modifiers") is not None:
        raise ContractError(f"{where}: term {name!r} has modifiers, which this pipeline does not reproduce")
    joints = term.get("joint_names", list(action_joints) if ours == "last_action" else None)
    for key, reference in (("joint_pos_offsets", "default_joint_pos"), ("joint_vel_offsets", None)):
        for k, value in enumerate(term.get(key) or []):
            want = art[reference][joints[k]] if reference else 0.0
            if abs(float(value) - want) > _FLOAT32:
                raise ContractError(f"{where}.{key}[{k}]: {value}, our term {ours!r} needs {want}")
    over = term.get("overloads") or {}
    history = int(over.get("history_length") or 0)
    if history and not over.get("flatten_history_dim", True):
        raise ContractError(f"{where}: term {name!r} keeps an unflattened history: not supported")
    out = {"name": ours, "history": max(history, 1)}
    if over.get("scale") is not None:
        out["scale"] = over["scale"]
    if over.get("clip") is not None:
        out["clip"] = [float(v) for v in over["clip"]]
    if joints is not None and ours in JOINT_TERMS:
        out["joints"] = list(joints)
    return out


def import_isaaclab(
    path: Path, robot_name: str, task_name: str, policy_file: str = "policy.onnx", group: str = "policy"
) -> str:
    """contract.toml's text for the policy an Isaac Lab environment's IO_descriptors.yaml describes,
    on our robot ``robot_name`` (the same joint names) and task ``task_name`` (its terms). Every term
    the import cannot map faithfully is a ContractError naming it; the result is read back strictly."""
    from pipeline.tasks import make_task
    from robots import RobotError, load

    where = str(path)
    data = _yaml(Path(path))
    try:
        robot = load(robot_name)
        task = make_task(task_name, robot)
    except (RobotError, ValueError) as exc:
        raise ContractError(f"{where}: {exc}") from None
    scene = _keys(data["scene"], {"dt", "physics_dt", "decimation"}, f"{where}: scene")
    timestep = _number(scene.get("physics_dt"), f"{where}: scene.physics_dt", True)
    decimation = scene.get("decimation")
    if not isinstance(decimation, int) or decimation < 1:
        raise ContractError(f"{where}: scene.decimation: expected a positive integer, got {decimation!r}")
    art = _articulation(data, robot, where)
    action = _isaac_action(data, robot, art, where)
    group_terms = (data["observations"] or {}).get(group)
    if not isinstance(group_terms, list) or not group_terms:
        raise ContractError(f"{where}: observations.{group}: no terms")
    task_terms = {t.name: t for t in task.observation_terms()}
    terms = [
        _isaac_term(t, task_terms, art, action["joints"], f"{where}: observations.{group}[{k}]")
        for k, t in enumerate(group_terms)
    ]
    histories = {t.pop("history") for t in terms}
    if len(histories) > 1:
        raise ContractError(f"{where}: observations.{group}: terms with different history lengths {sorted(histories)}")
    doc = {
        "version": FORMAT_VERSION,
        "robot": robot.name,
        "task": task.name,
        "policy": policy_file,
        "control": {"timestep_s": timestep, "decimation": decimation},
        "joints": {"names": list(art["names"]), "default_pose": [art["default_joint_pos"][n] for n in art["names"]]},
        "action": {**action, "joints": list(action["joints"]), "scale": list(action["scale"])},
        "observation": {"history_length": histories.pop(), "history_layout": "per_term", "term": terms},
    }
    if "limits" in art:
        doc["joints"]["position_limits"] = [list(art["limits"][n]) for n in art["names"]]
    if action["mapping"] == "pd_target":
        doc["action"]["kp"] = [art["default_joint_stiffness"][n] for n in action["joints"]]
        doc["action"]["kd"] = [art["default_joint_damping"][n] for n in action["joints"]]
    return f"# Imported from {Path(path).name} (Isaac Lab IO descriptors) by pipeline.external_policy.\n" + toml_text(
        doc
    )


def contract_of(contract: PolicyContract, policy_file: str, joint_order: tuple[str, ...] | None = None) -> str:
    """contract.toml's text for one of our own (memoryless or history) policies, exported as
    ``policy_file``: what a user would write for it, in ``joint_order`` (default: the robot's). A
    network taking another joint order is driven correctly only if it was built for that order."""
    from robots import load

    robot = load(contract.robot)
    order = tuple(joint_order or contract.joint_names)
    actions = tuple(n for n in order if n in contract.actuated)
    by_joint = dict(zip(contract.joint_names, contract.default_pose, strict=True))
    per_action = {k: dict(zip(contract.actuated, getattr(contract, k), strict=True)) for k in ("action_scale",)}
    action: dict = {
        "mapping": "pd_target" if contract.actuator_kind == "pd" else "torque",
        "joints": list(actions),
        "scale": [per_action["action_scale"][n] for n in actions],
        "clip": contract.action_clip,
    }
    if contract.actuator_kind == "pd":
        gains = {k: dict(zip(robot.actuated, getattr(robot, k), strict=True)) for k in ("kp", "kd")}
        action |= {k: [gains[k][n] for n in actions] for k in ("kp", "kd")}
    terms = []
    for t in contract.observation:
        term: dict = {"name": t.name, "scale": list(t.scale)}
        index = JOINT_TERMS.get(t.name)
        if index is not None:
            names = order if index == "joints" else actions
            canonical = contract.joint_names if index == "joints" else contract.actuated
            term["joints"] = list(names)
            term["scale"] = [t.scale[canonical.index(n)] for n in names]
        terms.append(term)
    doc = {
        "version": FORMAT_VERSION,
        "robot": contract.robot,
        "task": contract.task,
        "policy": policy_file,
        "control": {"timestep_s": contract.timestep_s, "decimation": contract.decimation},
        "joints": {"names": list(order), "default_pose": [by_joint[n] for n in order]},
        "action": action,
        "observation": {"history_length": contract.memory.history_length, "history_layout": "stacked", "term": terms},
    }
    return toml_text(doc)


def toml_text(doc: dict) -> str:
    """TOML for a contract document: scalars and lists at the top, then tables, then arrays of tables."""

    def value(v) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    def body(table: dict, prefix: str) -> list[str]:
        lines = [f"{k} = {value(v)}" for k, v in table.items() if not isinstance(v, dict) and not _tables(v)]
        for k, v in table.items():
            if isinstance(v, dict):
                lines += ["", f"[{prefix}{k}]", *body(v, f"{prefix}{k}.")]
        for k, v in table.items():
            if _tables(v):
                for item in v:
                    lines += ["", f"[[{prefix}{k}]]", *body(item, f"{prefix}{k}.")]
        return lines

    return "\n".join(body(doc, "")) + "\n"


def _tables(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def main(argv: list[str] | None = None) -> int:
    """``python -m pipeline.external_policy import-isaaclab IO_descriptors.yaml --robot R --task T --out DIR/contract.toml``"""
    parser = argparse.ArgumentParser(prog="python -m pipeline.external_policy")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("import-isaaclab", help="write contract.toml from Isaac Lab's IO_descriptors.yaml")
    p.add_argument("descriptors", type=Path, help="IO_descriptors.yaml (scripts/environments/export_io_descriptors.py)")
    p.add_argument("--robot", required=True, help="the registered robot with the same joint names")
    p.add_argument("--task", required=True, help="the task whose terms the policy observes")
    p.add_argument("--policy-file", default="policy.onnx", help="the network beside the contract (default policy.onnx)")
    p.add_argument("--group", default="policy", help="the observation group the policy reads (default policy)")
    p.add_argument("--out", required=True, type=Path, help="the contract.toml to write (must not exist)")
    args = parser.parse_args(argv)
    try:
        if args.out.exists():
            raise ContractError(f"{args.out} already exists")
        text = import_isaaclab(args.descriptors, args.robot, args.task, args.policy_file, args.group)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    except ContractError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
