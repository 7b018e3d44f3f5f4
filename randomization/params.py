"""Engine-neutral physical parameters, always relative to the robot's nominal description.

Two forms of the same thing:

- ``PhysicsParams``: named (links and joints by name), frozen, JSON round-trip; what configs,
  reality profiles and reports hold. Anything not named is nominal.
- ``ParamBatch``: arrays for N environments, ordered by ``robot.link_names``,
  ``robot.joint_names`` and ``robot.actuated``; what backends consume.

Meaning of each field (applied to nominal, so applying the same parameters twice gives the same
model — perturbations never compound):

- ``link_mass_scale``: mass = nominal mass x scale. The link's rotational inertia scales with it
  (same shape, denser material).
- ``link_com_offset_m``: COM = nominal COM + offset, in the link frame.
- ``link_inertia_scale``: rotational inertia about the COM additionally x scale.
- ``joint_damping_delta``: viscous damping added to nominal (N·m·s/rad or N·s/m).
- ``joint_friction_delta``: Coulomb friction added to nominal (N·m or N).
- ``joint_armature_delta``: rotor inertia added to nominal (kg·m² or kg); nominal is 0.
- ``pd_gain_scale``: kp and kd x scale, per actuated joint.
- ``torque_limit_scale``: torque limit x scale, per actuated joint.
- ``foot_friction_scale``: Coulomb coefficient between a foot and the ground = the robot's nominal
  ``ground_friction`` x scale, per foot (legged robots; no columns for the others).

Actuator dynamics (``MOTOR_FIELDS``: ParamBatch only, per actuated joint, 0 = none; the meaning of the
proxy's ``ProxyTerms`` of the same names, which ``pipeline.sim.mujoco_backend`` states):

- ``motor_time_constant_s``: first-order lag between the commanded (saturated) and the applied
  torque, s.
- ``torque_speed_limit``: the torque available in the direction of motion falls linearly from the
  torque limit at rest to 0 at this multiple of the URDF velocity limit.

They are not in ``PARAM_FIELDS``, for a reason at each of its readers: the critic's privileged
observation concatenates ``PARAM_FIELDS`` (two more columns per actuator would change every
config's network), and ``PhysicsParams`` (configs, calibrated nominals, reports) names only
``PARAM_FIELDS``. Backends that cannot express them refuse non-neutral values by name
(``Simulator.supported_params``; ``non_nominal`` covers ``BATCH_FIELDS``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from robots import Robot


class ParamError(ValueError):
    """Parameters that cannot be applied; the message names the key."""


LINK_FIELDS = ("link_mass_scale", "link_com_offset_m", "link_inertia_scale")
JOINT_FIELDS = ("joint_damping_delta", "joint_friction_delta", "joint_armature_delta")
ACTUATOR_FIELDS = ("pd_gain_scale", "torque_limit_scale")
FOOT_FIELDS = ("foot_friction_scale",)
PARAM_FIELDS = LINK_FIELDS + JOINT_FIELDS + ACTUATOR_FIELDS + FOOT_FIELDS
MOTOR_FIELDS = ("motor_time_constant_s", "torque_speed_limit")
"""Actuator dynamics, per actuated joint: ParamBatch fields outside PARAM_FIELDS (module docstring)."""
BATCH_FIELDS = PARAM_FIELDS + MOTOR_FIELDS
"""Every ParamBatch field."""
NEUTRAL: dict[str, float] = {
    **{name: 0.0 if name.endswith(("_delta", "_offset_m")) else 1.0 for name in PARAM_FIELDS},
    **dict.fromkeys(MOTOR_FIELDS, 0.0),
}
"""The value of each field that leaves the robot nominal: 1 for scales, 0 for deltas, offsets and the
actuator dynamics (0 = none)."""


@dataclass(frozen=True)
class PhysicsParams:
    """Named perturbations relative to nominal; see the module docstring for each field."""

    link_mass_scale: dict[str, float] = field(default_factory=dict)
    link_com_offset_m: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    link_inertia_scale: dict[str, float] = field(default_factory=dict)
    joint_damping_delta: dict[str, float] = field(default_factory=dict)
    joint_friction_delta: dict[str, float] = field(default_factory=dict)
    joint_armature_delta: dict[str, float] = field(default_factory=dict)
    pd_gain_scale: dict[str, float] = field(default_factory=dict)
    torque_limit_scale: dict[str, float] = field(default_factory=dict)
    foot_friction_scale: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            f.name: {k: (list(v) if isinstance(v, tuple) else v) for k, v in getattr(self, f.name).items()}
            for f in fields(self)
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> PhysicsParams:
        unknown = set(data) - set(PARAM_FIELDS)
        if unknown:
            raise ParamError(f"unknown physics parameter(s): {', '.join(sorted(unknown))}")
        out = {}
        for name, table in data.items():
            if not isinstance(table, dict):
                raise ParamError(f"{name}: expected a table of name = value, got {table!r}")
            clean = {}
            for key, value in table.items():
                if name == "link_com_offset_m":
                    if not (isinstance(value, (list, tuple)) and len(value) == 3):
                        raise ParamError(f"{name}.{key}: expected [x, y, z] in metres, got {value!r}")
                    clean[key] = tuple(_number(v, f"{name}.{key}") for v in value)
                else:
                    clean[key] = _number(value, f"{name}.{key}")
            out[name] = clean
        return cls(**out)

    @classmethod
    def from_json(cls, text: str) -> PhysicsParams:
        return cls.from_dict(json.loads(text))


def _number(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParamError(f"{key}: expected a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class ParamBatch:
    """Per-environment parameter arrays; field meanings as in PhysicsParams."""

    link_mass_scale: np.ndarray  # (N, L)
    link_com_offset_m: np.ndarray  # (N, L, 3)
    link_inertia_scale: np.ndarray  # (N, L)
    joint_damping_delta: np.ndarray  # (N, J)
    joint_friction_delta: np.ndarray  # (N, J)
    joint_armature_delta: np.ndarray  # (N, J)
    pd_gain_scale: np.ndarray  # (N, A)
    torque_limit_scale: np.ndarray  # (N, A)
    foot_friction_scale: np.ndarray  # (N, F)
    motor_time_constant_s: np.ndarray | None = None  # (N, A); None: neutral (0), as when built without it
    torque_speed_limit: np.ndarray | None = None  # (N, A); None: neutral (0)

    def __post_init__(self):
        # Optional, so that code building a batch from PARAM_FIELDS alone (a profile's compose) still
        # does: the actuator dynamics are then none.
        for name in MOTOR_FIELDS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.zeros(self.pd_gain_scale.shape))

    @property
    def num_envs(self) -> int:
        return self.link_mass_scale.shape[0]

    @classmethod
    def nominal(cls, robot: Robot, num_envs: int) -> ParamBatch:
        n, nl, nj, na = (
            num_envs,
            len(robot.link_names),
            robot.n_joints,
            len(robot.actuated),
        )
        shapes = {
            "link_mass_scale": (n, nl),
            "link_com_offset_m": (n, nl, 3),
            "link_inertia_scale": (n, nl),
            "joint_damping_delta": (n, nj),
            "joint_friction_delta": (n, nj),
            "joint_armature_delta": (n, nj),
            "pd_gain_scale": (n, na),
            "torque_limit_scale": (n, na),
            "foot_friction_scale": (n, len(robot.feet)),
            "motor_time_constant_s": (n, na),
            "torque_speed_limit": (n, na),
        }
        return cls(**{k: np.full(s, NEUTRAL[k]) for k, s in shapes.items()})

    @classmethod
    def from_params(
        cls,
        robot: Robot,
        params: list[PhysicsParams] | PhysicsParams,
        num_envs: int | None = None,
    ) -> ParamBatch:
        """Arrays from named parameters: one PhysicsParams per env, or one repeated num_envs times."""
        if isinstance(params, PhysicsParams):
            params = [params] * (num_envs or 1)
        batch = cls.nominal(robot, len(params))
        order = {
            **dict.fromkeys(LINK_FIELDS, robot.link_names),
            **dict.fromkeys(JOINT_FIELDS, robot.joint_names),
            **dict.fromkeys(ACTUATOR_FIELDS, robot.actuated),
            **dict.fromkeys(FOOT_FIELDS, robot.foot_names),
        }
        for i, p in enumerate(params):
            for name in PARAM_FIELDS:
                names = order[name]
                for key, value in getattr(p, name).items():
                    if key not in names:
                        what = {
                            **dict.fromkeys(LINK_FIELDS, "link"),
                            **dict.fromkeys(ACTUATOR_FIELDS, "actuated joint"),
                            **dict.fromkeys(FOOT_FIELDS, "foot"),
                        }.get(name, "joint")
                        raise ParamError(
                            f"{name}.{key}: robot '{robot.name}' has no such {what} (has: {', '.join(names)})"
                        )
                    getattr(batch, name)[i, names.index(key)] = value
        batch.validate(robot)
        return batch

    @classmethod
    def concatenate(cls, batches: list[ParamBatch] | tuple[ParamBatch, ...]) -> ParamBatch:
        """One batch holding the environments of ``batches`` in order."""
        return cls(**{name: np.concatenate([getattr(b, name) for b in batches]) for name in BATCH_FIELDS})

    def non_nominal(self) -> tuple[str, ...]:
        """Fields that differ from nominal in any environment (the actuator dynamics included)."""
        return tuple(name for name in BATCH_FIELDS if np.any(getattr(self, name) != NEUTRAL[name]))

    def validate(self, robot: Robot) -> None:
        for name in BATCH_FIELDS:
            if not np.all(np.isfinite(getattr(self, name))):
                raise ParamError(f"{name}: values must be finite")
        for name in MOTOR_FIELDS:
            if getattr(self, name).shape != self.pd_gain_scale.shape:
                raise ParamError(f"{name}: expected shape {self.pd_gain_scale.shape} (N, actuated joints)")
            if np.any(getattr(self, name) < 0):
                raise ParamError(f"{name}: values must be >= 0 (0 = none)")
        for name in (
            "link_mass_scale",
            "link_inertia_scale",
            "pd_gain_scale",
            "torque_limit_scale",
            "foot_friction_scale",
        ):
            if np.any(getattr(self, name) <= 0):
                raise ParamError(f"{name}: scales must be positive")
        nominal = {
            "joint_damping_delta": np.array([j.damping for j in robot.joints]),
            "joint_friction_delta": np.array([j.friction for j in robot.joints]),
            "joint_armature_delta": np.zeros(robot.n_joints),
        }
        for name, base in nominal.items():
            if np.any(base + getattr(self, name) < 0):
                raise ParamError(f"{name}: nominal + delta must be non-negative")

    # --- the resolved physical quantities every backend applies (one mapping, not one per engine)

    def link_mass_kg(self, robot: Robot) -> np.ndarray:
        nominal = np.array([li.mass_kg for li in _link_inertials(robot)])
        return nominal * self.link_mass_scale

    def link_com_m(self, robot: Robot) -> np.ndarray:
        nominal = np.array([li.com_m for li in _link_inertials(robot)])
        return nominal + self.link_com_offset_m

    def link_inertia_factor(self) -> np.ndarray:
        """(N, L) factor on the nominal rotational inertia about the COM (a scalar keeps its axes)."""
        return self.link_mass_scale * self.link_inertia_scale

    def link_inertia_kgm2(self, robot: Robot) -> np.ndarray:
        """(N, L, 3, 3) rotational inertia about the COM, link axes."""
        nominal = np.array([li.inertia_com_kgm2 for li in _link_inertials(robot)])
        return nominal * self.link_inertia_factor()[..., None, None]

    def joint_damping(self, robot: Robot) -> np.ndarray:
        return np.array([j.damping for j in robot.joints]) + self.joint_damping_delta

    def joint_friction(self, robot: Robot) -> np.ndarray:
        return np.array([j.friction for j in robot.joints]) + self.joint_friction_delta

    def joint_armature(self, robot: Robot) -> np.ndarray:
        return self.joint_armature_delta.copy()

    def kp(self, robot: Robot) -> np.ndarray:
        return np.array(robot.kp) * self.pd_gain_scale

    def kd(self, robot: Robot) -> np.ndarray:
        return np.array(robot.kd) * self.pd_gain_scale

    def torque_limit(self, robot: Robot) -> np.ndarray:
        return np.array(robot.torque_limit) * self.torque_limit_scale

    def foot_friction(self, robot: Robot) -> np.ndarray:
        """(N, F) Coulomb coefficient between each foot and the ground."""
        return robot.ground_friction * self.foot_friction_scale


def _link_inertials(robot: Robot):
    by_name = {li.name: li for li in robot.urdf.inertials}
    return [by_name[n] for n in robot.link_names]
