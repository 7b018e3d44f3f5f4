"""Reality profiles: what the training simulator does not model, or models wrongly.

A profile is one fixed world (not a distribution). Its terms are split by where they act, so that
each reaches the one place that applies it and a world is never built with half a profile:

- ``PhysicsTerms`` -- systematic inertial errors, joint friction, damping and armature, torque
  saturation and PD gain error. Every backend can express them: they compose onto any
  ``ParamBatch`` (relative to nominal) through ``PhysicsTerms.compose``.
- ``ProxyTerms`` -- what only the reality proxy models: an unmodelled payload, stiction, a
  torque-speed limit, first-order motor lag and the proxy's own (finer) integration timestep; and
  for legged robots the ground: contact compliance, foot radius error, a slope, uneven ground.
  The proxy backend takes the whole profile and applies its physics and proxy terms itself.
- ``LoopTerms`` -- properties of the control loop, not of physics: action latency, control-period
  jitter, sensor noise, bias and quantisation. One argument of the task environment.

The ``nominal`` profile is the training simulator's nominal world: the proxy then reproduces
MuJoCo within the parity tolerance.

Profiles are data: ``PROFILES`` holds nominal, mild, moderate and severe, and
``RealityProfile.from_dict`` reads user-defined ones from one flat table per profile (each key
belongs to exactly one group; unknown keys name the key).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from randomization.params import ParamBatch, ParamError


def _check_finite(terms: object, key: str) -> None:
    for f in fields(terms):
        value = getattr(terms, f.name)
        if isinstance(value, str) or value is None:
            continue
        values = value if isinstance(value, tuple) else (value,)
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
            raise ParamError(f"{key}.{f.name}: expected finite numbers, got {value!r}")


def _check_non_negative(terms: object, key: str, names: tuple[str, ...]) -> None:
    for name in names:
        if getattr(terms, name) < 0:
            raise ParamError(f"{key}.{name}: must be >= 0, got {getattr(terms, name)}")


def _check_integer(terms: object, key: str, names: tuple[str, ...]) -> None:
    for name in names:
        if int(getattr(terms, name)) != getattr(terms, name):
            raise ParamError(f"{key}.{name}: must be an integer, got {getattr(terms, name)}")


@dataclass(frozen=True)
class PhysicsTerms:
    """Errors every backend expresses through ``ParamBatch``."""

    mass_error: float = 0.0
    """Every link's mass (and its inertia) x (1 + mass_error)."""
    inertia_error: float = 0.0
    """Every link's rotational inertia additionally x (1 + inertia_error)."""
    com_offset_m: float = 0.0
    """Every link's COM shifted by this along each axis of its frame (m)."""
    coulomb_friction: float = 0.0
    """Coulomb friction added to every joint (N·m or N)."""
    viscous_damping: float = 0.0
    """Viscous damping added to every joint (N·m·s/rad or N·s/m)."""
    armature_error: float = 0.0
    """Rotor inertia added to every joint (kg·m² or kg)."""
    torque_limit_scale: float = 1.0
    """Actuator saturation: the torque limit x scale."""
    pd_gain_error: float = 0.0
    """PD gains x (1 + pd_gain_error)."""
    ground_friction_error: float = 0.0
    """Foot-ground Coulomb coefficient x (1 + ground_friction_error) (legged robots)."""

    def validate(self, key: str) -> None:
        _check_finite(self, key)
        _check_non_negative(self, key, ("com_offset_m", "coulomb_friction", "viscous_damping", "armature_error"))
        for name in ("mass_error", "inertia_error", "pd_gain_error", "ground_friction_error"):
            if getattr(self, name) <= -1:
                raise ParamError(f"{key}.{name}: must be > -1 (a scale of 1 + error), got {getattr(self, name)}")
        if self.torque_limit_scale <= 0:
            raise ParamError(f"{key}.torque_limit_scale: must be > 0, got {self.torque_limit_scale}")

    def compose(self, params: ParamBatch) -> ParamBatch:
        """``params`` (relative to nominal) with these errors on top: scales multiply, deltas add.

        Composing onto nominal gives exactly the profile's values (1.0 x s == s, 0.0 + d == d), and
        the result is still relative to nominal, so applying it never compounds.
        """
        return ParamBatch(
            link_mass_scale=params.link_mass_scale * (1 + self.mass_error),
            link_com_offset_m=params.link_com_offset_m + self.com_offset_m,
            link_inertia_scale=params.link_inertia_scale * (1 + self.inertia_error),
            joint_damping_delta=params.joint_damping_delta + self.viscous_damping,
            joint_friction_delta=params.joint_friction_delta + self.coulomb_friction,
            joint_armature_delta=params.joint_armature_delta + self.armature_error,
            pd_gain_scale=params.pd_gain_scale * (1 + self.pd_gain_error),
            torque_limit_scale=params.torque_limit_scale * self.torque_limit_scale,
            foot_friction_scale=params.foot_friction_scale * (1 + self.ground_friction_error),
        )


@dataclass(frozen=True)
class ProxyTerms:
    """What only the reality proxy models (no training simulator here expresses these)."""

    payload_mass_fraction: float = 0.0
    """An unmodelled point mass on the payload link, as a fraction of that link's mass."""
    payload_link: str = ""
    """Link carrying the payload ('' = a legged robot's base link, the trunk; else the last massive link)."""
    payload_offset_m: tuple[float, float, float] | None = None
    """Payload position in the payload link's frame, relative to the link's COM (m). None (the
    default): the COM's own offset from the link frame, so the payload sits at twice the COM's
    distance from the joint. A payload at the COM would add no moment about it and barely change
    the dynamics a policy feels (a reviewed cart-pole scored *higher* with it)."""
    stiction_ratio: float = 1.0
    """Static over sliding friction (>= 1): a joint at rest breaks away only above ratio x friction."""
    torque_speed_limit: float = 0.0
    """Torque-speed limit: the available torque falls linearly to 0 at this multiple of the URDF
    velocity limit (0 = no limit)."""
    motor_time_constant_s: float = 0.0
    """First-order lag between commanded and applied torque (0 = none)."""
    timestep_divisor: int = 1
    """The proxy integrates at the robot's timestep / divisor."""
    # Contact terms: they act on legged robots (robots with feet) only.
    contact_compliance_m_per_n: float = 0.0
    """Normal compliance of the proxy's rigid contacts: a foot sinks this much per newton it carries."""
    foot_radius_error_m: float = 0.0
    """Each foot sphere's radius + this (worn or different rubber feet)."""
    ground_slope_rad: float = 0.0
    """The ground tilted by this about the world y axis, downhill towards +x (``Simulator.set_ground_slope``)."""
    ground_step_height_m: float = 0.0
    """Uneven ground: square tiles (``GROUND_TILE_M``) whose heights are drawn uniform in +-this."""

    def payload_link_name(self, robot) -> str:
        """The link carrying the payload: ``payload_link``, or unnamed, a legged robot's trunk (what
        it carries) and an arm's last massive link (a tool). Not checked against the robot."""
        return self.payload_link or (robot.base_link if robot.floating_base else robot.link_names[-1])

    def payload_position_m(self, com_m: np.ndarray) -> np.ndarray:
        """Where the payload sits in the payload link's frame, given that link's COM there."""
        com_m = np.asarray(com_m, dtype=np.float64)
        return com_m + (com_m if self.payload_offset_m is None else np.asarray(self.payload_offset_m))

    def validate(self, key: str) -> None:
        _check_finite(self, key)
        _check_non_negative(
            self,
            key,
            (
                "payload_mass_fraction",
                "torque_speed_limit",
                "motor_time_constant_s",
                "contact_compliance_m_per_n",
                "ground_step_height_m",
            ),
        )
        if abs(self.ground_slope_rad) >= math.pi / 4:
            raise ParamError(f"{key}.ground_slope_rad: must be within +-pi/4, got {self.ground_slope_rad}")
        if self.stiction_ratio < 1:
            raise ParamError(f"{key}.stiction_ratio: must be >= 1, got {self.stiction_ratio}")
        _check_integer(self, key, ("timestep_divisor",))
        if self.timestep_divisor < 1:
            raise ParamError(f"{key}.timestep_divisor: must be >= 1, got {self.timestep_divisor}")


@dataclass(frozen=True)
class LoopTerms:
    """The control loop's imperfections, applied by the task environment in every backend."""

    latency_steps: int = 0
    """Action latency in control steps (added to any latency the DR draws)."""
    jitter_substeps: int = 0
    """Control-period jitter: each control step lasts decimation +- up to this many physics steps."""
    noise_scale: float = 0.0
    """Sensor noise, as a multiple of each observation term's noise std (added to the DR's draw)."""
    bias_scale: float = 0.0
    """Constant per-episode sensor bias, as a multiple of each term's noise std (added to the DR's draw)."""
    quantization: float = 0.0
    """Encoder resolution of measured joint positions (rad or m; 0 = none)."""

    def validate(self, key: str) -> None:
        _check_finite(self, key)
        _check_non_negative(self, key, tuple(f.name for f in fields(self)))
        _check_integer(self, key, ("latency_steps", "jitter_substeps"))


_GROUPS = {"physics": PhysicsTerms, "proxy": ProxyTerms, "loop": LoopTerms}
_GROUP_OF = {f.name: group for group, cls in _GROUPS.items() for f in fields(cls)}
"""Each flat profile key -> the group that holds it."""


@dataclass(frozen=True)
class RealityProfile:
    """One named world: physics, proxy and loop terms (see the module docstring)."""

    name: str
    physics: PhysicsTerms = PhysicsTerms()
    proxy: ProxyTerms = ProxyTerms()
    loop: LoopTerms = LoopTerms()

    def validate(self, where: str = "profile") -> RealityProfile:
        key = f"{where}.{self.name}"
        for group in _GROUPS:
            getattr(self, group).validate(key)
        return self

    def to_dict(self) -> dict:
        """One flat table: name and every term (the form profiles files and episode tables hold)."""
        data = {"name": self.name}
        for group in _GROUPS:
            terms = getattr(self, group)
            data.update({f.name: getattr(terms, f.name) for f in fields(terms)})
        offset = self.proxy.payload_offset_m
        data["payload_offset_m"] = None if offset is None else list(offset)
        return data

    @classmethod
    def from_dict(cls, data: dict, where: str = "profile") -> RealityProfile:
        name = data.get("name")
        if not isinstance(name, str) or not name:
            raise ParamError(f"{where}: a profile needs a name")
        grouped: dict[str, dict] = {group: {} for group in _GROUPS}
        for k, value in data.items():
            if k == "name":
                continue
            if k not in _GROUP_OF:
                known = sorted(["name", *_GROUP_OF])
                raise ParamError(f"{where}.{name}.{k}: unknown key (known: {', '.join(known)})")
            grouped[_GROUP_OF[k]][k] = value
        if grouped["proxy"].get("payload_offset_m") is not None:
            offset = grouped["proxy"]["payload_offset_m"]
            if not (isinstance(offset, (list, tuple)) and len(offset) == 3):
                raise ParamError(f"{where}.{name}.payload_offset_m: expected [x, y, z] in metres")
            grouped["proxy"]["payload_offset_m"] = tuple(offset)
        terms = {group: _GROUPS[group](**values) for group, values in grouped.items()}
        return cls(name, **terms).validate(where)

    def with_value(self, key: str, value: float) -> RealityProfile:
        """This profile with one flat key (e.g. ``mass_error``) set to ``value``, validated."""
        if key not in _GROUP_OF:
            raise ParamError(f"profile.{self.name}.{key}: unknown key")
        group = _GROUP_OF[key]
        return replace(self, **{group: replace(getattr(self, group), **{key: value})}).validate()

    def value(self, key: str) -> float:
        """The value of one flat key."""
        return getattr(getattr(self, _GROUP_OF[key]), key)


def make_profile(name: str, **terms) -> RealityProfile:
    """A validated profile from flat keyword terms (``mass_error=0.1, latency_steps=1, ...``)."""
    return RealityProfile.from_dict({"name": name, **terms})


PROFILES: dict[str, RealityProfile] = {
    p.name: p
    for p in (
        make_profile("nominal"),
        make_profile(
            "mild",
            mass_error=0.05,
            inertia_error=0.05,
            com_offset_m=0.002,
            coulomb_friction=0.01,
            stiction_ratio=1.2,
            viscous_damping=0.01,
            armature_error=0.001,
            torque_limit_scale=0.95,
            pd_gain_error=-0.05,
            motor_time_constant_s=0.005,
            ground_friction_error=-0.1,
            contact_compliance_m_per_n=1e-5,
            foot_radius_error_m=0.001,
            ground_step_height_m=0.005,
            noise_scale=1.0,
            bias_scale=0.5,
            quantization=0.001,
            timestep_divisor=1,
        ),
        make_profile(
            "moderate",
            mass_error=0.1,
            inertia_error=0.1,
            com_offset_m=0.005,
            payload_mass_fraction=0.1,
            coulomb_friction=0.03,
            stiction_ratio=1.5,
            viscous_damping=0.03,
            armature_error=0.003,
            torque_limit_scale=0.9,
            # A motor's no-load speed sits 10-30 % above its rated speed; 2x (before) let the
            # Panda's wrist run at 1.7x its URDF limit under a constant target.
            torque_speed_limit=1.25,
            pd_gain_error=-0.1,
            motor_time_constant_s=0.01,
            ground_friction_error=-0.25,
            contact_compliance_m_per_n=3e-5,
            foot_radius_error_m=0.002,
            ground_slope_rad=0.03,
            ground_step_height_m=0.01,
            latency_steps=1,
            jitter_substeps=1,
            noise_scale=1.5,
            bias_scale=1.0,
            quantization=0.002,
            timestep_divisor=2,
        ),
        make_profile(
            "severe",
            mass_error=0.2,
            inertia_error=0.2,
            com_offset_m=0.01,
            payload_mass_fraction=0.25,
            coulomb_friction=0.05,
            stiction_ratio=2.0,
            viscous_damping=0.05,
            armature_error=0.005,
            torque_limit_scale=0.8,
            torque_speed_limit=1.0,
            pd_gain_error=-0.2,
            motor_time_constant_s=0.02,
            ground_friction_error=-0.4,
            contact_compliance_m_per_n=1e-4,
            foot_radius_error_m=0.005,
            ground_slope_rad=0.07,
            ground_step_height_m=0.02,
            latency_steps=2,
            jitter_substeps=2,
            noise_scale=2.0,
            bias_scale=2.0,
            quantization=0.005,
            timestep_divisor=2,
        ),
    )
}

GROUND_TILE_M = 0.25
"""Side of the square tiles of uneven ground (``ground_step_height_m``): about a Go1's step length."""

ROBUSTNESS_GRID: dict[str, tuple[float, ...]] = {
    "mass_error": (0.0, 0.1, 0.2, 0.35, 0.5),
    "payload_mass_fraction": (0.0, 0.1, 0.25, 0.5, 1.0),
    "coulomb_friction": (0.0, 0.02, 0.05, 0.1, 0.2),
    "motor_time_constant_s": (0.0, 0.01, 0.02, 0.04, 0.08),
    "latency_steps": (0, 1, 2, 3, 4),
    "noise_scale": (0.0, 1.0, 2.0, 4.0, 8.0),
    "torque_limit_scale": (1.0, 0.9, 0.75, 0.6, 0.4),
    "pd_gain_error": (0.0, -0.1, -0.2, -0.35, -0.5),
    # Ground terms: legged robots only (LEGGED_ONLY_SWEEPS). Foot-ground mu x (1 + error): 1.0 ->
    # 0.1 on the Go1 (nominal mu 1.0); tiles up to +-6 cm: neighbouring tiles differ by up to 12 cm,
    # 0.44 x the Go1's 0.274 m stand height.
    "ground_friction_error": (0.0, -0.25, -0.5, -0.75, -0.9),
    "ground_step_height_m": (0.0, 0.01, 0.02, 0.04, 0.06),
}
"""Per-parameter severities for robustness sweeps (each pushed alone over the nominal profile).
The first entry is the nominal value."""
LEGGED_ONLY_SWEEPS = ("ground_friction_error", "ground_step_height_m")
"""Sweeps of the ground under the feet: nothing for them to act on in a fixed-base robot."""
