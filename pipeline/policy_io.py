"""The observation/action contract: written once, saved beside the policy as ``policy.json``,
and the only thing an evaluator reads to drive the policy in another engine.

Observation vector = concatenation, in contract order, of (raw term + noise + bias) * scale.
Command = offset + scale * clip(action, -clip, clip): joint torques (torque robots) or PD
position targets (PD robots), per actuated joint in contract order; PD targets are then clipped to
the joints' position limits (``target_limits``), here and nowhere else, so that every engine that
drives the policy commands the same targets.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

CONTRACT_VERSION = 2
"""Version 2 added ``target_limits``: a version-1 policy was trained on PD targets outside the joint
limits, which MuJoCo's soft limit alone absorbed."""


class ContractError(ValueError):
    """A policy contract that does not match, or cannot be read; the message names the mismatch."""


@dataclass(frozen=True)
class ObsTerm:
    name: str
    size: int
    scale: tuple[float, ...]
    """Multiplies the raw value (per element), so the network sees O(1) inputs."""
    noise_std: tuple[float, ...]
    """Sensor noise in raw units at DR obs_noise_scale 1 (per element)."""


@dataclass(frozen=True)
class PolicyContract:
    robot: str
    task: str
    joint_names: tuple[str, ...]
    actuated: tuple[str, ...]
    actuator_kind: str
    timestep_s: float
    decimation: int
    episode_steps: int
    """Control steps per episode."""
    default_pose: tuple[float, ...]
    observation: tuple[ObsTerm, ...]
    action_scale: tuple[float, ...]
    action_offset: tuple[float, ...]
    action_clip: float
    target_limits: tuple[tuple[float, float], ...]
    """PD robots: per actuated joint, the (lower, upper) position limits (rad or m; infinite where
    unlimited, null in policy.json) that targets are clipped to. A target past a limit only
    pushes the joint into its end stop, which each engine resolves differently (MuJoCo's soft limit
    yields, a rigid one does not): Panda reach targets reached 3.36 rad against a 3.07 limit.
    Empty for torque robots (their commands are torques, clamped by the torque limit)."""

    @property
    def obs_dim(self) -> int:
        return sum(t.size for t in self.observation)

    @property
    def num_actions(self) -> int:
        return len(self.actuated)

    @property
    def control_dt_s(self) -> float:
        return self.timestep_s * self.decimation

    def noise_std(self) -> np.ndarray:
        return np.concatenate([np.asarray(t.noise_std, dtype=np.float64) for t in self.observation])

    def scale(self) -> np.ndarray:
        return np.concatenate([np.asarray(t.scale, dtype=np.float64) for t in self.observation])

    def assemble(self, terms: dict[str, np.ndarray], perturbation: np.ndarray | None = None) -> np.ndarray:
        """(N, obs_dim) observation from raw terms (N, size) each; perturbation (N, obs_dim) is
        added in raw units before scaling (sensor noise and bias)."""
        missing = [t.name for t in self.observation if t.name not in terms]
        if missing:
            raise ContractError(f"observation terms missing: {', '.join(missing)}")
        raw = np.concatenate([terms[t.name].reshape(-1, t.size) for t in self.observation], axis=1)
        if perturbation is not None:
            raw = raw + perturbation
        return raw * self.scale()

    def command(self, action: np.ndarray) -> np.ndarray:
        """(N, A) commands for (N, A) actions: offset + scale * clip(action), PD targets clipped to
        ``target_limits``."""
        clipped = np.clip(action, -self.action_clip, self.action_clip)
        command = np.asarray(self.action_offset) + np.asarray(self.action_scale) * clipped
        if self.target_limits:
            lower, upper = np.asarray(self.target_limits, dtype=np.float64).T
            command = np.clip(command, lower, upper)
        return command

    def check_robot(self, robot) -> None:
        """Refuse a robot this policy was not made for, naming the mismatch."""
        if tuple(robot.joint_names) != self.joint_names:
            raise ContractError(
                f"policy joints {list(self.joint_names)} do not match robot '{robot.name}' joints {list(robot.joint_names)}"
            )
        if tuple(robot.actuated) != self.actuated:
            raise ContractError(
                f"policy actuates {list(self.actuated)}, robot '{robot.name}' actuates {list(robot.actuated)}"
            )
        if robot.actuator_kind != self.actuator_kind:
            raise ContractError(
                f"policy expects {self.actuator_kind} actuators, robot '{robot.name}' has {robot.actuator_kind}"
            )
        if robot.timestep_s != self.timestep_s or robot.decimation != self.decimation:
            raise ContractError(
                f"policy runs at dt {self.timestep_s} s x {self.decimation}, robot '{robot.name}' at {robot.timestep_s} s x {robot.decimation}"
            )

    def to_json(self) -> str:
        data = asdict(self)
        data["version"] = CONTRACT_VERSION
        data["obs_dim"] = self.obs_dim
        # JSON has no infinity: an unlimited side is null.
        data["target_limits"] = [[v if math.isfinite(v) else None for v in pair] for pair in self.target_limits]
        return json.dumps(data, indent=2, allow_nan=False)

    @classmethod
    def from_json(cls, text: str, where: str = "policy.json") -> PolicyContract:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ContractError(f"{where}: not valid JSON ({exc})") from None
        if not isinstance(data, dict) or "version" not in data:
            raise ContractError(f"{where}: not a policy contract (no version)")
        if data["version"] != CONTRACT_VERSION:
            raise ContractError(
                f"{where}: policy contract version {data['version']!r}, this pipeline reads version "
                f"{CONTRACT_VERSION} (version 2 clips PD targets to the joint limits): retrain the policy"
            )
        try:
            obs_dim = data.pop("obs_dim")
            data.pop("version")
            data["observation"] = tuple(
                ObsTerm(t["name"], int(t["size"]), tuple(t["scale"]), tuple(t["noise_std"]))
                for t in data["observation"]
            )
            for key in ("joint_names", "actuated", "default_pose", "action_scale", "action_offset"):
                data[key] = tuple(data[key])
            data["target_limits"] = tuple(_limit_pair(pair) for pair in data["target_limits"])
            contract = cls(**data)
        except (KeyError, TypeError, ValueError) as exc:
            raise ContractError(f"{where}: malformed contract ({exc})") from None
        if contract.obs_dim != obs_dim:
            raise ContractError(f"{where}: obs_dim {obs_dim} does not match its terms ({contract.obs_dim})")
        return contract

    def save(self, path: Path) -> None:
        path.write_text(self.to_json())

    @classmethod
    def load(cls, path: Path) -> PolicyContract:
        try:
            return cls.from_json(path.read_text(), str(path))
        except FileNotFoundError:
            raise ContractError(f"{path}: no such policy contract") from None


def _limit_pair(pair) -> tuple[float, float]:
    """A (lower, upper) pair of policy.json's target_limits; null is unlimited."""
    lower, upper = pair
    return (-math.inf if lower is None else float(lower), math.inf if upper is None else float(upper))


Policy = Callable[[np.ndarray], np.ndarray]
"""(N, obs_dim) observations -> (N, A) actions, float64."""


def load_torchscript(path: Path, obs_dim: int | None = None, num_actions: int | None = None) -> Policy:
    """The TorchScript policy at ``path`` (normaliser inside) as a numpy function, on the CPU.

    With ``obs_dim`` and ``num_actions`` (from the contract) the policy is probed once with a zero
    observation, so a policy that does not fit its contract is refused here by name, not deep
    inside an episode. A missing, truncated or foreign file is a ContractError naming the file.
    """
    import torch  # here, not at module level: tasks and reports import the contract without torch

    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: no such policy file")
    try:
        model = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as exc:
        raise ContractError(
            f"{path}: cannot load the TorchScript policy (truncated or not a policy: {str(exc).splitlines()[0][:120]})"
        ) from None
    model.eval()
    if obs_dim is not None:
        try:
            with torch.inference_mode():
                out = model(torch.zeros(1, obs_dim))
        except RuntimeError as exc:
            raise ContractError(
                f"{path}: the policy does not take {obs_dim} observations ({str(exc).splitlines()[0][:120]})"
            ) from None
        if num_actions is not None and tuple(out.shape) != (1, num_actions):
            raise ContractError(f"{path}: the policy gives {tuple(out.shape)[1:]} actions, the contract {num_actions}")

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return model(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

    return act
