"""Reality profiles: what the training simulator does not model, or models wrongly.

A profile is one fixed world (not a distribution): systematic inertial errors and an unmodelled
payload, joint friction with stiction, armature error, an actuator model (torque saturation, a
torque-speed limit, PD gain error, first-order motor lag), action latency and control-period
jitter, sensor noise, bias and quantisation, and the proxy's own (finer) integration timestep.
The ``nominal`` profile is the training simulator's nominal world: the proxy then reproduces
MuJoCo within the parity tolerance.

Profiles are data: ``PROFILES`` holds nominal, mild, moderate and severe, and
``RealityProfile.from_dict`` reads user-defined ones from config (unknown keys name the key).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from randomization.distributions import DomainRandomization, Range
from randomization.params import ParamError


@dataclass(frozen=True)
class RealityProfile:
    name: str
    mass_error: float = 0.0
    """Every link's mass (and its inertia) x (1 + mass_error)."""
    inertia_error: float = 0.0
    """Every link's rotational inertia additionally x (1 + inertia_error)."""
    com_offset_m: float = 0.0
    """Every link's COM shifted by this along each axis of its frame (m)."""
    payload_mass_fraction: float = 0.0
    """An unmodelled point mass on the payload link, as a fraction of that link's mass."""
    payload_link: str = ""
    """Link carrying the payload ('' = the last massive link)."""
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Payload position in the payload link's frame, relative to the link's COM (m)."""
    coulomb_friction: float = 0.0
    """Coulomb friction added to every joint (N·m or N)."""
    stiction_ratio: float = 1.0
    """Static over sliding friction (>= 1): a joint at rest breaks away only above ratio x friction."""
    viscous_damping: float = 0.0
    """Viscous damping added to every joint (N·m·s/rad or N·s/m)."""
    armature_error: float = 0.0
    """Rotor inertia added to every joint (kg·m² or kg)."""
    torque_limit_scale: float = 1.0
    """Actuator saturation: the torque limit x scale."""
    torque_speed_limit: float = 0.0
    """Torque-speed limit: the available torque falls linearly to 0 at this multiple of the URDF
    velocity limit (0 = no limit)."""
    pd_gain_error: float = 0.0
    """PD gains x (1 + pd_gain_error)."""
    motor_time_constant_s: float = 0.0
    """First-order lag between commanded and applied torque (0 = none)."""
    latency_steps: int = 0
    """Action latency in control steps."""
    jitter_substeps: int = 0
    """Control-period jitter: each control step lasts decimation +- up to this many physics steps."""
    noise_scale: float = 0.0
    """Sensor noise, as a multiple of each observation term's noise std."""
    bias_scale: float = 0.0
    """Constant per-episode sensor bias, as a multiple of each term's noise std."""
    quantization: float = 0.0
    """Encoder resolution of measured joint positions (rad or m; 0 = none)."""
    timestep_divisor: int = 1
    """The proxy integrates at the robot's timestep / divisor."""

    def validate(self, where: str = "profile") -> RealityProfile:
        key = f"{where}.{self.name}"
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("name", "payload_link"):
                continue
            values = value if isinstance(value, tuple) else (value,)
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
                raise ParamError(f"{key}.{f.name}: expected finite numbers, got {value!r}")
        non_negative = (
            "com_offset_m",
            "payload_mass_fraction",
            "coulomb_friction",
            "viscous_damping",
            "armature_error",
            "torque_speed_limit",
            "motor_time_constant_s",
            "latency_steps",
            "jitter_substeps",
            "noise_scale",
            "bias_scale",
            "quantization",
        )
        for name in non_negative:
            if getattr(self, name) < 0:
                raise ParamError(f"{key}.{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("mass_error", "inertia_error", "pd_gain_error"):
            if getattr(self, name) <= -1:
                raise ParamError(f"{key}.{name}: must be > -1 (a scale of 1 + error), got {getattr(self, name)}")
        if self.torque_limit_scale <= 0:
            raise ParamError(f"{key}.torque_limit_scale: must be > 0, got {self.torque_limit_scale}")
        if self.stiction_ratio < 1:
            raise ParamError(f"{key}.stiction_ratio: must be >= 1, got {self.stiction_ratio}")
        for name in ("latency_steps", "jitter_substeps", "timestep_divisor"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ParamError(f"{key}.{name}: must be an integer, got {getattr(self, name)}")
        if self.timestep_divisor < 1:
            raise ParamError(f"{key}.timestep_divisor: must be >= 1, got {self.timestep_divisor}")
        return self

    def to_dict(self) -> dict:
        data = asdict(self)
        data["payload_offset_m"] = list(self.payload_offset_m)
        return data

    @classmethod
    def from_dict(cls, data: dict, where: str = "profile") -> RealityProfile:
        name = data.get("name")
        if not isinstance(name, str) or not name:
            raise ParamError(f"{where}: a profile needs a name")
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise ParamError(f"{where}.{name}.{k}: unknown key (known: {', '.join(sorted(known))})")
        values = dict(data)
        if "payload_offset_m" in values:
            offset = values["payload_offset_m"]
            if not (isinstance(offset, (list, tuple)) and len(offset) == 3):
                raise ParamError(f"{where}.{name}.payload_offset_m: expected [x, y, z] in metres")
            values["payload_offset_m"] = tuple(offset)
        return cls(**values).validate(where)

    def with_value(self, field_name: str, value: float) -> RealityProfile:
        return replace(self, **{field_name: value}).validate()

    def randomization(self) -> DomainRandomization:
        """The world terms expressible as (degenerate) DR ranges, for the task environment."""

        def fixed(x: float) -> Range:
            return Range(float(x), float(x))

        return DomainRandomization(
            link_mass_scale=fixed(1 + self.mass_error),
            link_com_offset_m=fixed(self.com_offset_m),
            link_inertia_scale=fixed(1 + self.inertia_error),
            joint_damping_delta=fixed(self.viscous_damping),
            joint_friction_delta=fixed(self.coulomb_friction),
            joint_armature_delta=fixed(self.armature_error),
            pd_gain_scale=fixed(1 + self.pd_gain_error),
            torque_limit_scale=fixed(self.torque_limit_scale),
            action_latency_steps=fixed(self.latency_steps),
            obs_noise_scale=fixed(self.noise_scale),
            obs_bias_scale=fixed(self.bias_scale),
        ).validate()


PROFILES: dict[str, RealityProfile] = {
    p.name: p.validate()
    for p in (
        RealityProfile("nominal"),
        RealityProfile(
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
            noise_scale=1.0,
            bias_scale=0.5,
            quantization=0.001,
            timestep_divisor=1,
        ),
        RealityProfile(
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
            torque_speed_limit=2.0,
            pd_gain_error=-0.1,
            motor_time_constant_s=0.01,
            latency_steps=1,
            jitter_substeps=1,
            noise_scale=1.5,
            bias_scale=1.0,
            quantization=0.002,
            timestep_divisor=2,
        ),
        RealityProfile(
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
            latency_steps=2,
            jitter_substeps=2,
            noise_scale=2.0,
            bias_scale=2.0,
            quantization=0.005,
            timestep_divisor=2,
        ),
    )
}

ROBUSTNESS_GRID: dict[str, tuple[float, ...]] = {
    "mass_error": (0.0, 0.1, 0.2, 0.35, 0.5),
    "payload_mass_fraction": (0.0, 0.1, 0.25, 0.5, 1.0),
    "coulomb_friction": (0.0, 0.02, 0.05, 0.1, 0.2),
    "motor_time_constant_s": (0.0, 0.01, 0.02, 0.04, 0.08),
    "latency_steps": (0, 1, 2, 3, 4),
    "noise_scale": (0.0, 1.0, 2.0, 4.0, 8.0),
    "torque_limit_scale": (1.0, 0.9, 0.75, 0.6, 0.4),
    "pd_gain_error": (0.0, -0.1, -0.2, -0.35, -0.5),
}
"""Per-parameter severities for robustness sweeps (each pushed alone over the nominal profile).
The first entry is the nominal value."""
