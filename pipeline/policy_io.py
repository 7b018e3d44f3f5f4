"""The observation/action contract: written once, saved beside the policy as ``policy.json``,
and the only thing an evaluator reads to drive the policy in another engine.

Observation vector = concatenation, in contract order, of (raw term + noise + bias) * scale.
Command = offset + scale * clip(action, -clip, clip): joint torques (torque robots) or PD
position targets (PD robots), per actuated joint in contract order; PD targets are then clipped to
the joints' position limits (``target_limits``), here and nowhere else, so that every engine that
drives the policy commands the same targets.

Memory (``Memory``, contract version 3): what the policy carries from one control step to the next,
and the rule that drives it, here and nowhere else (training and every evaluator use these classes):

- ``history-K``: the exported network takes the last K observation vectors stacked, oldest first,
  ``(N, K * obs_dim)``; at an episode's first step the history is filled with that step's
  observation (K copies). Each observation carries the task's ``last_action`` term, so the stack
  holds the last K actions too.
- ``gru`` / ``lstm``: the exported network takes ``(obs, h)`` (GRU) or ``(obs, h, c)`` (LSTM) and
  returns ``(actions, h)`` / ``(actions, h, c)``; each state tensor is ``(layers, N, hidden_size)``
  (torch's ``nn.GRU``/``nn.LSTM`` layout) and starts as zeros at an episode's first step. In ONNX
  the inputs are ``obs``, ``h_in`` [, ``c_in``] and the outputs ``actions``, ``h_out`` [, ``c_out``].

Memory is per environment: a reset (termination, time-out, or the start of a run) re-initialises
that environment's memory alone.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

CONTRACT_VERSION = 3
"""Version 2 added ``target_limits``: a version-1 policy was trained on PD targets outside the joint
limits, which MuJoCo's soft limit alone absorbed. Version 3 added ``memory``. A memoryless contract
is still written as version 2, byte for byte as before, so that the policies and baselines made
before memory existed, and the readers of that time, keep working; both versions are read."""
READABLE_VERSIONS = (2, 3)
MEMORYLESS_VERSION = 2


class ContractError(ValueError):
    """A policy contract that does not match, or cannot be read; the message names the mismatch."""


UNBOUNDED = (-math.inf, math.inf)


@dataclass(frozen=True)
class ObsTerm:
    name: str
    size: int
    scale: tuple[float, ...]
    """Multiplies the raw value (per element), so the network sees O(1) inputs."""
    noise_std: tuple[float, ...]
    """Sensor noise in raw units at DR obs_noise_scale 1 (per element)."""
    clip: tuple[float, float] = UNBOUNDED
    """(lower, upper) bounds in raw units, applied after noise and bias and before the scale (Isaac
    Lab's order). Unbounded for this pipeline's own policies, and then absent from policy.json."""
    order: tuple[int, ...] = ()
    """The elements of the task's raw term this term takes, in the policy's order: a contract written
    for another joint order (``pipeline.external_policy``). () takes the raw term as it is (this
    pipeline's own policies: the identity, absent from policy.json)."""


MEMORY_KINDS = ("none", "history", "gru", "lstm")
MEMORY_SPECS = '"none", "history-K" (K >= 2 stacked observations), "gru" or "lstm"'
RESET_RULE = "episode_start"
"""When memory starts afresh: at the first control step of each episode, per environment."""
HISTORY_ORDER = "oldest_first"
HISTORY_PADDING = "repeat_first"
"""At an episode's first step every slot of the history holds that step's observation."""
INITIAL_STATE = "zeros"
_HISTORY_SPEC = re.compile(r"history-([1-9][0-9]*)")
_RECURRENT_STATES = {"gru": ("h",), "lstm": ("h", "c")}


@dataclass(frozen=True)
class Memory:
    """What a policy remembers between control steps (see the module docstring for the rules)."""

    kind: str = "none"
    """One of MEMORY_KINDS."""
    history_length: int = 1
    """history: observations stacked (K); 1 otherwise."""
    rnn_layers: int = 0
    """gru/lstm: recurrent layers; 0 otherwise."""
    rnn_hidden_size: int = 0
    """gru/lstm: hidden units per layer; 0 otherwise."""

    @classmethod
    def parse(cls, spec: object, rnn_hidden_size: int = 64, rnn_layers: int = 1) -> Memory:
        """``"none"``, ``"history-K"``, ``"gru"`` or ``"lstm"``; ValueError names a bad one."""
        if spec == "none":
            return cls()
        if isinstance(spec, str) and spec in _RECURRENT_STATES:
            if rnn_hidden_size < 1 or rnn_layers < 1:
                raise ValueError(
                    f"a {spec} needs positive layers and hidden size, got {rnn_layers} x {rnn_hidden_size}"
                )
            return cls(str(spec), 1, int(rnn_layers), int(rnn_hidden_size))
        match = _HISTORY_SPEC.fullmatch(spec) if isinstance(spec, str) else None
        if match is None or int(match.group(1)) < 2:
            raise ValueError(f"expected {MEMORY_SPECS}, got {spec!r}")
        return cls("history", int(match.group(1)))

    @property
    def spec(self) -> str:
        """The config's spelling: ``none``, ``history-8``, ``gru``, ``lstm``."""
        return f"history-{self.history_length}" if self.kind == "history" else self.kind

    @property
    def recurrent(self) -> bool:
        return self.kind in _RECURRENT_STATES

    @property
    def state_names(self) -> tuple[str, ...]:
        """The recurrent state tensors, in the exported network's input and output order."""
        return _RECURRENT_STATES.get(self.kind, ())

    def state_shape(self, num_envs: int) -> tuple[int, int, int]:
        """Shape of each recurrent state tensor for ``num_envs`` environments."""
        return (self.rnn_layers, num_envs, self.rnn_hidden_size)

    def input_dim(self, obs_dim: int) -> int:
        """Width of the exported network's first input."""
        return obs_dim * self.history_length

    def describe(self, obs_dim: int) -> str:
        """The inputs this memory gives the network, for error messages."""
        if self.kind == "history":
            return f"{self.input_dim(obs_dim)} inputs ({self.history_length} stacked observations of {obs_dim})"
        state = ", ".join(f"{n} {self.state_shape(1)}" for n in self.state_names)
        return f"{obs_dim} observations" + (f" and state {state}" if state else "")

    def to_dict(self, obs_dim: int) -> dict:
        """policy.json's ``memory``: the sizes and the rules, so a reader can check it drives them."""
        data: dict = {"kind": self.kind, "input_dim": self.input_dim(obs_dim)}
        if self.kind == "history":
            data |= {"length": self.history_length, "order": HISTORY_ORDER, "padding": HISTORY_PADDING}
        elif self.recurrent:
            data |= {
                "layers": self.rnn_layers,
                "hidden_size": self.rnn_hidden_size,
                "state": list(self.state_names),
                "state_shape": [self.rnn_layers, None, self.rnn_hidden_size],  # null: the batch (N)
                "initial_state": INITIAL_STATE,
            }
        data["reset"] = RESET_RULE
        return data

    @classmethod
    def from_dict(cls, data: object, obs_dim: int, where: str = "policy.json") -> Memory:
        """policy.json's ``memory``, strictly: unknown keys, other sizes or rules than this pipeline
        implements are a ContractError naming the key."""
        at = f"{where}: memory"
        if not isinstance(data, dict):
            raise ContractError(f"{at}: expected an object, got {data!r}")
        kind = data.get("kind")
        if kind not in MEMORY_KINDS:
            raise ContractError(f"{at}.kind: expected one of {', '.join(MEMORY_KINDS)}, got {kind!r}")
        if kind == "history":
            memory = cls("history", _positive(data.get("length"), f"{at}.length"))
            if memory.history_length < 2:
                raise ContractError(f"{at}.length: a history holds at least 2 observations")
        elif kind in _RECURRENT_STATES:
            layers = _positive(data.get("layers"), f"{at}.layers")
            memory = cls(kind, 1, layers, _positive(data.get("hidden_size"), f"{at}.hidden_size"))
        else:
            memory = cls()
        expected = memory.to_dict(obs_dim)
        for key in data:
            if key not in expected:
                raise ContractError(f"{at}.{key}: unknown key for memory '{kind}' (known: {', '.join(expected)})")
        for key, value in expected.items():
            if key not in data:
                raise ContractError(f"{at}.{key}: missing")
            if data[key] != value:
                raise ContractError(
                    f"{at}.{key}: {data[key]!r} does not match memory '{memory.spec}' of {obs_dim} observations "
                    f"(this pipeline writes and drives {value!r})"
                )
        return memory


NO_MEMORY = Memory()


def _positive(value: object, key: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ContractError(f"{key}: expected a positive integer, got {value!r}")
    return value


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
    memory: Memory = field(default=NO_MEMORY)
    """What the policy carries between control steps (the policy's, not the task's: a task's
    contract has none, and the train stage sets it from ``[policy] memory``)."""
    action_order: tuple[int, ...] = ()
    """Per policy action, the index in ``actuated`` of the joint it drives: the policy's joint order
    where it differs from the robot's (``pipeline.external_policy``). () is the identity (this
    pipeline's own policies, absent from policy.json). ``action_scale``, ``action_offset`` and
    ``target_limits`` always follow ``actuated``."""

    @property
    def obs_dim(self) -> int:
        """One control step's observation vector (a history policy's input is ``input_dim``)."""
        return sum(t.size for t in self.observation)

    @property
    def input_dim(self) -> int:
        """Width of the exported network's first input: obs_dim, or K * obs_dim for a history."""
        return self.memory.input_dim(self.obs_dim)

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
        # The joint reordering of a contract written for another joint order happens here (term
        # ``order``) and in ``command`` (``action_order``), nowhere else; () is the identity.
        raw = np.concatenate(
            [
                terms[t.name].reshape(len(terms[t.name]), -1)[:, t.order]
                if t.order
                else terms[t.name].reshape(-1, t.size)
                for t in self.observation
            ],
            axis=1,
        )
        if perturbation is not None:
            raw = raw + perturbation
        if any(t.clip != UNBOUNDED for t in self.observation):
            lower, upper = (np.concatenate([np.full(t.size, t.clip[k]) for t in self.observation]) for k in (0, 1))
            raw = np.clip(raw, lower, upper)
        return raw * self.scale()

    def command(self, action: np.ndarray) -> np.ndarray:
        """(N, A) commands, in ``actuated`` order, for (N, A) actions in the policy's order (see
        ``action_order``): offset + scale * clip(action), PD targets clipped to ``target_limits``."""
        clipped = np.clip(action, -self.action_clip, self.action_clip)
        if self.action_order:
            clipped = clipped[:, np.argsort(self.action_order)]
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
        del data["memory"]
        # A memoryless contract is version 2, byte for byte: see CONTRACT_VERSION.
        data["version"] = MEMORYLESS_VERSION if self.memory == NO_MEMORY else CONTRACT_VERSION
        data["obs_dim"] = self.obs_dim
        # JSON has no infinity: an unlimited side is null.
        data["target_limits"] = [[v if math.isfinite(v) else None for v in pair] for pair in self.target_limits]
        # Joint order and term bounds (external contracts) only where set: our own policy.json is
        # byte for byte what it was before they existed.
        if not self.action_order:
            del data["action_order"]
        if not math.isfinite(self.action_clip):
            data["action_clip"] = None
        for term in data["observation"]:
            if term["clip"] == UNBOUNDED:
                del term["clip"]
            else:
                term["clip"] = [v if math.isfinite(v) else None for v in term["clip"]]
            if not term["order"]:
                del term["order"]
        if self.memory != NO_MEMORY:
            data["memory"] = self.memory.to_dict(self.obs_dim)
        return json.dumps(data, indent=2, allow_nan=False)

    @classmethod
    def from_json(cls, text: str, where: str = "policy.json") -> PolicyContract:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ContractError(f"{where}: not valid JSON ({exc})") from None
        if not isinstance(data, dict) or "version" not in data:
            raise ContractError(f"{where}: not a policy contract (no version)")
        version = data["version"]
        if version not in READABLE_VERSIONS or isinstance(version, bool):
            raise ContractError(
                f"{where}: policy contract version {version!r}, this pipeline reads versions "
                f"{' and '.join(map(str, READABLE_VERSIONS))} (version 2 clips PD targets to the joint limits, "
                "3 adds policy memory): retrain the policy"
            )
        memory = data.pop("memory", None)
        if (memory is None) != (version == MEMORYLESS_VERSION):
            raise ContractError(
                f"{where}: a version {version} contract "
                + ("has no memory key" if version == MEMORYLESS_VERSION else "needs a memory key")
            )
        try:
            obs_dim = data.pop("obs_dim")
            data.pop("version")
            data["observation"] = tuple(
                ObsTerm(
                    t["name"],
                    int(t["size"]),
                    tuple(t["scale"]),
                    tuple(t["noise_std"]),
                    _limit_pair(t.get("clip", (None, None))),
                    tuple(int(i) for i in t.get("order", ())),
                )
                for t in data["observation"]
            )
            for key in ("joint_names", "actuated", "default_pose", "action_scale", "action_offset"):
                data[key] = tuple(data[key])
            data["action_order"] = tuple(int(i) for i in data.get("action_order", ()))
            if data.get("action_clip", 0.0) is None:
                data["action_clip"] = math.inf
            data["target_limits"] = tuple(_limit_pair(pair) for pair in data["target_limits"])
            contract = cls(**data)
        except (KeyError, TypeError, ValueError) as exc:
            raise ContractError(f"{where}: malformed contract ({exc})") from None
        if contract.obs_dim != obs_dim:
            raise ContractError(f"{where}: obs_dim {obs_dim} does not match its terms ({contract.obs_dim})")
        if memory is not None:
            contract = replace(contract, memory=Memory.from_dict(memory, obs_dim, where))
        return contract

    def save(self, path: Path) -> None:
        path.write_text(self.to_json())

    @classmethod
    def load(cls, path: Path) -> PolicyContract:
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ContractError(f"{path}: no such policy contract") from None
        except UnicodeDecodeError as exc:  # a ValueError, but no ContractError: would be a traceback
            raise ContractError(f"{path}: not a policy contract (not UTF-8 text: {exc.reason})") from None
        except OSError as exc:  # a folder, unreadable
            raise ContractError(f"{path}: cannot read the policy contract ({exc.strerror})") from None
        return cls.from_json(text, str(path))


def _limit_pair(pair) -> tuple[float, float]:
    """A (lower, upper) pair of policy.json's target_limits; null is unlimited."""
    lower, upper = pair
    return (-math.inf if lower is None else float(lower), math.inf if upper is None else float(upper))


Policy = Callable[[np.ndarray], np.ndarray]
"""(N, obs_dim) observations -> (N, A) actions, float64. A policy with memory (``MemoryPolicy``)
also has ``reset(ids=None)``; drive any policy through ``reset_memory`` at episode boundaries."""


def reset_memory(policy: Policy, ids: np.ndarray | None = None) -> None:
    """Environments ``ids`` start new episodes: a policy with memory forgets them (``None``: all of
    them, and the next call may bring a batch of another size). A memoryless policy (a plain
    function) has nothing to forget."""
    reset = getattr(policy, "reset", None)
    if reset is not None and (ids is None or len(ids)):
        reset(ids)


class ObservationHistory:
    """The last K observation vectors of N environments, stacked oldest first: ``(N, K * obs_dim)``.

    ``reset(ids)`` marks environments whose next observation starts an episode; ``push`` fills
    every slot of those with it (HISTORY_PADDING), so an episode never sees the one before it, and
    shifts the others' histories by one. Shared by training (the rsl-rl adapter) and evaluation."""

    def __init__(self, length: int):
        self.length = int(length)
        self._buffer: np.ndarray | None = None
        self._fresh: np.ndarray | None = None

    def reset(self, ids: np.ndarray | None = None) -> None:
        if ids is None or self._fresh is None:
            self._buffer = self._fresh = None  # sized again by the next push
        else:
            self._fresh[np.asarray(ids, dtype=np.int64)] = True

    def push(self, obs: np.ndarray) -> np.ndarray:
        """Append this step's (N, obs_dim) observations; returns the (N, K * obs_dim) stack."""
        obs = np.asarray(obs, dtype=np.float64)
        n, dim = obs.shape
        if self._buffer is None:
            self._buffer = np.empty((n, self.length, dim))
            self._fresh = np.ones(n, dtype=bool)
        elif self._buffer.shape[::2] != (n, dim):
            raise ValueError(
                f"observations of shape {obs.shape} for a history of {self._buffer.shape[0]} x {self._buffer.shape[2]}: "
                "reset it for a new batch"
            )
        self._buffer[:, :-1] = self._buffer[:, 1:]  # numpy copies overlapping slices safely
        self._buffer[:, -1] = obs
        fresh = self._fresh
        if fresh.any():
            self._buffer[fresh] = obs[fresh, None, :]
            fresh[:] = False
        return self._buffer.reshape(n, self.length * dim).copy()


StepFunction = Callable[[np.ndarray, tuple[np.ndarray, ...]], tuple[np.ndarray, tuple[np.ndarray, ...]]]
"""An exported network as a function: (float32 first input, float32 state tensors) -> (actions,
new state tensors)."""


class MemoryPolicy:
    """A policy with memory, driven from numpy by the contract's rule (see the module docstring):
    call it with one control step's ``(N, obs_dim)`` observations, ``reset(ids)`` at episode
    boundaries. The network behind it (TorchScript or ONNX) is a ``StepFunction``."""

    def __init__(self, step: StepFunction, memory: Memory):
        if memory == NO_MEMORY:
            raise ValueError("a memoryless policy is a plain function")
        self.memory = memory
        self._step = step
        self._history = ObservationHistory(memory.history_length) if memory.kind == "history" else None
        self.state: tuple[np.ndarray, ...] | None = None
        """The recurrent state tensors, (layers, N, hidden) each; None before the first call."""

    def reset(self, ids: np.ndarray | None = None) -> None:
        if self._history is not None:
            self._history.reset(ids)
        elif ids is None:
            self.state = None
        elif self.state is not None:
            ids = np.asarray(ids, dtype=np.int64)
            for tensor in self.state:
                tensor[:, ids] = 0.0  # INITIAL_STATE

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs)
        if self._history is not None:
            actions, _ = self._step(self._history.push(obs).astype(np.float32), ())
            return np.asarray(actions, dtype=np.float64)
        n = obs.shape[0]
        if self.state is None:
            self.state = tuple(np.zeros(self.memory.state_shape(n), dtype=np.float32) for _ in self.memory.state_names)
        elif self.state[0].shape[1] != n:
            raise ValueError(
                f"observations for {n} environments, a recurrent state for {self.state[0].shape[1]}: reset it"
            )
        actions, state = self._step(obs.astype(np.float32), self.state)
        self.state = tuple(np.array(s, dtype=np.float32) for s in state)
        return np.asarray(actions, dtype=np.float64)


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0][:160]


def _check_inputs(path: Path, given: list[str], memory: Memory) -> None:
    """Refuse a network whose inputs are not the ones its contract's memory drives."""
    expected = ["obs", *memory.state_names]
    if len(given) != len(expected):
        raise ContractError(
            f"{path}: the policy takes {len(given)} input(s) ({', '.join(given)}), its contract's memory "
            f"'{memory.spec}' drives {len(expected)} ({', '.join(expected)})"
        )


def _check_outputs(path: Path, outputs: tuple, contract: PolicyContract) -> None:
    """The probe's outputs (batch of 1): the actions, then each state tensor at its contract shape."""
    memory = contract.memory
    if len(outputs) != 1 + len(memory.state_names):
        raise ContractError(
            f"{path}: the policy returns {len(outputs)} output(s), its contract's memory '{memory.spec}' "
            f"needs {1 + len(memory.state_names)} (actions{''.join(', ' + n for n in memory.state_names)})"
        )
    if tuple(outputs[0].shape) != (1, contract.num_actions):
        raise ContractError(
            f"{path}: the policy gives {tuple(outputs[0].shape)[1:]} actions, the contract {contract.num_actions}"
        )
    for name, tensor in zip(memory.state_names, outputs[1:], strict=True):
        if tuple(tensor.shape) != memory.state_shape(1):
            raise ContractError(
                f"{path}: the policy returns state {name} of shape {tuple(tensor.shape)}, its contract "
                f"{memory.state_shape(1)} (layers, N, hidden)"
            )


def load_torchscript(path: Path, contract: PolicyContract | None = None) -> Policy:
    """The TorchScript policy at ``path`` (normaliser inside) as a numpy policy, on the CPU.

    With its ``contract`` the policy is probed once with zero inputs, so a policy that does not fit
    its contract (observation or history width, actions, recurrent state inputs and shapes) is
    refused here by name, not deep inside an episode; the contract's memory is driven by a
    ``MemoryPolicy``. Without one it is taken as memoryless, unprobed. A missing, truncated or
    foreign file is a ContractError naming the file.
    """
    import torch  # here, not at module level: tasks and reports import the contract without torch

    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: no such policy file")
    try:
        model = torch.jit.load(str(path), map_location="cpu")
    except (RuntimeError, ValueError, OSError) as exc:
        raise ContractError(
            f"{path}: cannot load the TorchScript policy (truncated or not a policy: {_first_line(exc)[:120]})"
        ) from None
    model.eval()
    memory = contract.memory if contract is not None else NO_MEMORY
    if contract is not None:
        schema = getattr(getattr(model, "forward", None), "schema", None)
        if schema is not None:
            _check_inputs(path, [a.name for a in schema.arguments[1:]], memory)
        probe = [torch.zeros(1, contract.input_dim), *(torch.zeros(memory.state_shape(1)) for _ in memory.state_names)]
        try:
            with torch.inference_mode():
                out = model(*probe)
        except (RuntimeError, torch.jit.Error) as exc:  # a scripted check raises torch.jit.Error
            raise ContractError(
                f"{path}: the policy does not take {memory.describe(contract.obs_dim)} ({_first_line(exc)[:120]})"
            ) from None
        _check_outputs(path, out if isinstance(out, tuple) else (out,), contract)

    if memory == NO_MEMORY:

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                return model(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)

        return act

    def step(x: np.ndarray, state: tuple[np.ndarray, ...]):
        with torch.inference_mode():
            out = model(torch.from_numpy(x), *(torch.from_numpy(s) for s in state))
        if not state:
            return out.numpy(), ()
        return out[0].numpy(), tuple(t.numpy() for t in out[1:])

    return MemoryPolicy(step, memory)


def onnx_names(memory: Memory) -> tuple[list[str], list[str]]:
    """The ONNX export's input and output names for this memory."""
    return ["obs", *(f"{n}_in" for n in memory.state_names)], ["actions", *(f"{n}_out" for n in memory.state_names)]


def load_onnx(path: Path, contract: PolicyContract) -> Policy:
    """The ONNX policy at ``path`` as a numpy policy (onnxruntime, CPU), driven like
    ``load_torchscript``'s: probed against its contract, its memory driven by a ``MemoryPolicy``.
    A memoryless export of a fixed batch of 1 (rsl-rl's) runs one environment at a time."""
    try:
        import onnxruntime as ort
    except ImportError:
        raise ContractError(f"{path}: reading an ONNX policy needs onnxruntime (pip install onnxruntime)") from None
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: no such policy file")
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1  # tiny networks: threads cost more than they give
    try:
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types, not exported stably
        raise ContractError(f"{path}: cannot load the ONNX policy ({_first_line(exc)[:120]})") from None
    memory = contract.memory
    inputs, outputs = onnx_names(memory)
    given = [i.name for i in session.get_inputs()]
    _check_inputs(path, given, memory)
    if given != inputs:
        raise ContractError(
            f"{path}: the policy's inputs are {given}, its contract's memory '{memory.spec}' names {inputs}"
        )
    batch = session.get_inputs()[0].shape[0]
    per_row = isinstance(batch, int)  # a fixed batch (rsl-rl exports batch 1): one environment per run

    def run(x: np.ndarray, state: tuple[np.ndarray, ...]):
        if not per_row:
            out = session.run(outputs, dict(zip(inputs, (x, *state), strict=True)))
            return out[0], tuple(out[1:])
        rows = [
            session.run(outputs, dict(zip(inputs, (x[i : i + 1], *(s[:, i : i + 1] for s in state)), strict=True)))
            for i in range(x.shape[0])
        ]
        return np.concatenate([r[0] for r in rows]), tuple(
            np.concatenate([r[k] for r in rows], axis=1) for k in range(1, len(outputs))
        )

    probe = (
        np.zeros((1, contract.input_dim), np.float32),
        *(np.zeros(memory.state_shape(1), np.float32) for _ in memory.state_names),
    )
    try:
        actions, state = run(probe[0], probe[1:])
    except Exception as exc:
        raise ContractError(
            f"{path}: the policy does not take {memory.describe(contract.obs_dim)} ({_first_line(exc)[:120]})"
        ) from None
    _check_outputs(path, (actions, *state), contract)
    if memory == NO_MEMORY:
        return lambda obs: run(np.asarray(obs, dtype=np.float32), ())[0].astype(np.float64)
    return MemoryPolicy(run, memory)
