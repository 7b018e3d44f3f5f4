"""Domain-randomisation distributions: uniform ranges, sampled with an explicit ``np.random.Generator``.

A ``DomainRandomization`` holds one ``Range`` per randomised quantity. The physical ones are
sampled into a ``ParamBatch`` (relative to nominal, so they never compound); the rest (latency,
observation noise and bias, pushes) are read by the environment wrappers that apply them.

Draw order (fixed, so one seed gives the same samples): ``sample_params`` draws every
ParamBatch field, always, in ``PARAM_FIELDS`` order -- link_mass_scale (n, L),
link_com_offset_m (n, L, 3), link_inertia_scale (n, L), joint_damping_delta (n, J),
joint_friction_delta (n, J), joint_armature_delta (n, J), pd_gain_scale (n, A),
torque_limit_scale (n, A), foot_friction_scale (n, 1) for legged robots (nothing for the others) --
each as one ``rng.uniform`` call in C order; then, for floating-base robots only, base_payload_kg (n,). A neutral range still
draws, so narrowing or widening one range never shifts the samples of the others.
``sample_latency`` is one ``rng.integers`` call of shape (n,).
The actuator dynamics (motor_time_constant_s, then torque_speed_limit, each (n, 1): one motor type per
environment, shared by its actuated joints) are drawn last, always, from a child generator of ``rng``
(``rng.spawn(1)[0]``, spawned once per call): spawning leaves ``rng``'s own stream untouched, so these
draws shift nothing that is drawn from ``rng`` after ``sample_params`` either (the environment draws
latency, noise and bias from the same generator next) -- configs without them sample bit for bit as
before they existed.

``matched-<profile>`` (``resolve``) is a level centred on a reality profile (``matched``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING

import numpy as np

from randomization.params import MOTOR_FIELDS, NEUTRAL, PARAM_FIELDS, ParamBatch, ParamError
from randomization.profiles import PROFILES, RealityProfile

if TYPE_CHECKING:
    from robots import Robot


@dataclass(frozen=True)
class Range:
    """A closed interval [low, high]; sampled uniformly."""

    low: float
    high: float

    def validate(
        self,
        key: str,
        *,
        min_value: float | None = None,
        max_value: float | None = None,
        positive: bool = False,
        integer: bool = False,
    ) -> None:
        """Raise ParamError naming ``key`` unless finite, low <= high and within the given bounds."""
        low, high = self.low, self.high
        if not all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) for v in (low, high)):
            raise ParamError(f"{key}: low and high must be finite, got [{low}, {high}]")
        if integer and not (float(low).is_integer() and float(high).is_integer()):
            raise ParamError(f"{key}: low and high must be integers, got [{low}, {high}]")
        if low > high:
            raise ParamError(f"{key}: low {low:g} is above high {high:g}")
        if positive and low <= 0:
            raise ParamError(f"{key}: low {low:g} must be > 0")
        if min_value is not None and low < min_value:
            raise ParamError(f"{key}: low {low:g} must be >= {min_value:g}")
        if max_value is not None and high > max_value:
            raise ParamError(f"{key}: high {high:g} must be <= {max_value:g}")

    def sample(self, rng: np.random.Generator, shape: int | tuple[int, ...]) -> np.ndarray:
        """Uniform draws in [low, high] (exactly low when low == high), float64."""
        return rng.uniform(self.low, self.high, size=shape)

    def scaled(self, factor: float, neutral: float) -> Range:
        """The range widened (factor > 1) or narrowed about ``neutral``."""
        return Range(neutral + factor * (self.low - neutral), neutral + factor * (self.high - neutral))


_ONE = Range(1.0, 1.0)
_ZERO = Range(0.0, 0.0)


@dataclass(frozen=True)
class DomainRandomization:
    """Uniform ranges for every randomised quantity; the defaults randomise nothing."""

    link_mass_scale: Range = _ONE
    """Factor on each link's nominal mass (rotational inertia follows it); > 0."""
    link_com_offset_m: Range = _ZERO
    """Metres added to each link's COM, each axis drawn independently from [low, high]; may be negative."""
    link_inertia_scale: Range = _ONE
    """Additional factor on each link's rotational inertia about its COM; > 0."""
    joint_damping_delta: Range = _ZERO
    """Viscous damping added to each joint's nominal, N·m·s/rad (N·s/m for prismatic); >= 0."""
    joint_friction_delta: Range = _ZERO
    """Coulomb friction added to each joint's nominal, N·m (N for prismatic); >= 0."""
    joint_armature_delta: Range = _ZERO
    """Rotor inertia added to each joint, kg·m² (kg for prismatic); >= 0."""
    pd_gain_scale: Range = _ONE
    """Factor on kp and kd of each actuated joint; > 0."""
    torque_limit_scale: Range = _ONE
    """Factor on each actuated joint's torque limit; > 0."""
    foot_friction_scale: Range = _ONE
    """Factor on the nominal ground friction, one draw per environment for all its feet (one ground);
    > 0. Robots without feet draw nothing."""
    base_payload_kg: Range = _ZERO
    """Mass added to a floating base (legged_gym's added_mass), kg, one draw per environment; applied
    as the base link's mass scale (its inertia follows, as a payload spread like the trunk). Fixed-base
    robots draw nothing."""
    action_latency_steps: Range = _ZERO
    """Delay of the applied action, in whole control steps, per episode; integers >= 0."""
    obs_noise_scale: Range = _ZERO
    """Multiplier on each observation term's noise std (0: no noise), per episode; >= 0."""
    obs_bias_scale: Range = _ZERO
    """Multiplier on each observation term's noise std giving a per-episode constant bias; >= 0."""
    push_force_n: Range = _ZERO
    """Magnitude of a random horizontal + vertical force impulse on a random link, N; >= 0."""
    push_probability: Range = _ZERO
    """Probability of a push at each control step; in [0, 1]."""
    motor_time_constant_s: Range = _ZERO
    """First-order lag between the commanded (saturated) and the applied torque, s, one draw per
    environment for all its actuators; >= 0 (0: none). The proxy's ``motor_time_constant_s``."""
    torque_speed_limit: Range = _ZERO
    """Torque-speed limit, one draw per environment for all its actuators: the torque available in
    the direction of motion falls linearly to 0 at this multiple of each joint's URDF velocity limit
    (the proxy's ``torque_speed_limit``). 0 = none, and small values are the *strongest* limits, so
    a range is either [0, 0] or lies above 0."""

    def validate(self, where: str = "randomization") -> DomainRandomization:
        """Raise ParamError naming ``where.<field>`` for any impossible range; returns self."""
        for f in fields(self):
            r = getattr(self, f.name)
            key = f"{where}.{f.name}"
            if not isinstance(r, Range):
                raise ParamError(f"{key}: expected a Range, got {r!r}")
            r.validate(key, **_CONSTRAINTS[f.name])
        _check_speed_limit(self.torque_speed_limit, f"{where}.torque_speed_limit")
        return self

    def to_dict(self) -> dict[str, list[float]]:
        """``{field: [low, high]}``; the actuator dynamics only when not [0, 0] (``from_dict`` reads an
        absent field as neutral), so the recorded config of a run without them -- a policy folder's
        config, a sweep cell's hash -- is what it was before they existed."""
        out = {}
        for f in fields(self):
            r = getattr(self, f.name)
            if f.name not in MOTOR_FIELDS or (r.low, r.high) != (0.0, 0.0):
                out[f.name] = [r.low, r.high]
        return out

    @classmethod
    def from_dict(cls, data: dict, where: str = "randomization") -> DomainRandomization:
        """From ``{field: [low, high]}`` or ``{field: x}`` (meaning [x, x]); absent fields stay neutral."""
        return cls(**_parse_ranges(data, where)).validate(where)

    def sample_params(self, robot: Robot, n: int, rng: np.random.Generator) -> ParamBatch:
        """Fresh per-env, per-link / per-joint independent draws; see the module docstring for the order."""
        self.validate()
        batch = ParamBatch.nominal(robot, n)
        for name in PARAM_FIELDS:
            array = getattr(batch, name)
            # One ground per environment: one friction draw shared by its feet (none without feet).
            shape = (n, min(array.shape[1], 1)) if name == "foot_friction_scale" else array.shape
            array[...] = getattr(self, name).sample(rng, shape)
        if robot.floating_base:
            base = robot.link_names.index(robot.base_link)
            base_mass = next(li.mass_kg for li in robot.urdf.inertials if li.name == robot.base_link)
            payload = self.base_payload_kg.sample(rng, n)
            batch.link_mass_scale[:, base] *= 1.0 + payload / base_mass
        # A child generator: rng's own stream stays as it was (the module docstring).
        motor = rng.spawn(1)[0]
        for name in MOTOR_FIELDS:
            getattr(batch, name)[...] = getattr(self, name).sample(motor, (n, 1))
        batch.validate(robot)
        return batch

    def sample_latency(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n,) int64 control-step latencies, uniform over the integers in [low, high] inclusive."""
        r = self.action_latency_steps
        r.validate("randomization.action_latency_steps", **_CONSTRAINTS["action_latency_steps"])
        return rng.integers(int(r.low), int(r.high), size=n, dtype=np.int64, endpoint=True)

    def scaled(self, factor: float) -> DomainRandomization:
        """Every range scaled about its neutral value (1 for scales, 0 otherwise) by ``factor``.

        Latency bounds are rounded to whole steps and the push probability clipped to [0, 1]; the
        torque-speed limit scales as a severity (``_scaled_speed_limit``: its limits divide by
        ``factor``); the result is validated (a factor that pushes a scale to <= 0 raises ParamError).
        """
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor) or factor < 0:
            raise ParamError(f"randomization.scale: factor must be a finite number >= 0, got {factor!r}")
        out = {}
        for f in fields(self):
            r = getattr(self, f.name).scaled(factor, _NEUTRAL[f.name])
            if f.name == "action_latency_steps":
                r = Range(float(math.floor(r.low + 0.5)), float(math.floor(r.high + 0.5)))
            elif f.name == "push_probability":
                r = Range(min(max(r.low, 0.0), 1.0), min(max(r.high, 0.0), 1.0))
            elif f.name == "torque_speed_limit":
                r = _scaled_speed_limit(getattr(self, f.name), factor)
            out[f.name] = r
        return DomainRandomization(**out).validate()


def _scaled_speed_limit(r: Range, factor: float) -> Range:
    """A torque-speed limit range scaled as a severity: 1 / limit (0 = none) scales about 0, so the
    limits themselves divide by ``factor`` (widening makes them stronger; factor 0: none)."""
    if r.high == 0.0 or factor == 0:
        return _ZERO
    return Range(r.low / factor, r.high / factor)


def _check_speed_limit(r: Range, key: str) -> None:
    if r.high > 0 and r.low <= 0:
        raise ParamError(
            f"{key}: 0 means no limit and values near 0 the strongest ones: "
            f"low must be > 0 unless the range is [0, 0], got [{r.low:g}, {r.high:g}]"
        )


_SCALES = ("link_mass_scale", "link_inertia_scale", "pd_gain_scale", "torque_limit_scale", "foot_friction_scale")
# The physical fields share ParamBatch's neutral values; latency, noise, bias and pushes are off at 0.
_NEUTRAL = {f.name: NEUTRAL.get(f.name, 0.0) for f in fields(DomainRandomization)}
_CONSTRAINTS: dict[str, dict] = {
    **{name: {"positive": True} for name in _SCALES},
    "link_com_offset_m": {},
    "base_payload_kg": {},
    **{
        name: {"min_value": 0.0}
        for name in (
            "joint_damping_delta",
            "joint_friction_delta",
            "joint_armature_delta",
            "obs_noise_scale",
            "obs_bias_scale",
            "push_force_n",
            "motor_time_constant_s",
            "torque_speed_limit",
        )
    },
    "action_latency_steps": {"min_value": 0.0, "integer": True},
    "push_probability": {"min_value": 0.0, "max_value": 1.0},
}


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _parse_ranges(data: object, where: str) -> dict[str, Range]:
    if not isinstance(data, dict):
        raise ParamError(f"{where}: expected a table of field = [low, high], got {data!r}")
    out = {}
    for name, value in data.items():
        key = f"{where}.{name}"
        if name not in _NEUTRAL:
            raise ParamError(f"{key}: unknown key (known: {', '.join(_NEUTRAL)})")
        if _is_number(value):
            out[name] = Range(float(value), float(value))
        elif isinstance(value, (list, tuple)) and len(value) == 2 and all(_is_number(v) for v in value):
            out[name] = Range(float(value[0]), float(value[1]))
        else:
            raise ParamError(f"{key}: expected [low, high] or a single number, got {value!r}")
    return out


def _preset(**ranges: tuple[float, float]) -> DomainRandomization:
    return DomainRandomization(**{k: Range(float(lo), float(hi)) for k, (lo, hi) in ranges.items()}).validate()


PRESETS: dict[str, DomainRandomization] = {
    "none": DomainRandomization(),
    "low": _preset(
        link_mass_scale=(0.9, 1.1),
        link_com_offset_m=(-0.005, 0.005),
        link_inertia_scale=(0.9, 1.1),
        joint_damping_delta=(0.0, 0.02),
        joint_friction_delta=(0.0, 0.02),
        joint_armature_delta=(0.0, 0.005),
        pd_gain_scale=(0.9, 1.1),
        torque_limit_scale=(0.95, 1.05),
        foot_friction_scale=(0.9, 1.1),
        base_payload_kg=(-0.5, 0.5),
        action_latency_steps=(0, 1),
        obs_noise_scale=(0.5, 1.0),
        obs_bias_scale=(0.0, 0.5),
        push_force_n=(0.0, 5.0),
        push_probability=(0.0, 0.02),
    ),
    "medium": _preset(
        link_mass_scale=(0.8, 1.2),
        link_com_offset_m=(-0.01, 0.01),
        link_inertia_scale=(0.8, 1.2),
        joint_damping_delta=(0.0, 0.04),
        joint_friction_delta=(0.0, 0.04),
        joint_armature_delta=(0.0, 0.01),
        pd_gain_scale=(0.8, 1.2),
        torque_limit_scale=(0.9, 1.1),
        foot_friction_scale=(0.75, 1.25),
        base_payload_kg=(-1.0, 1.0),
        action_latency_steps=(0, 2),
        obs_noise_scale=(0.5, 1.5),
        obs_bias_scale=(0.0, 1.0),
        push_force_n=(0.0, 10.0),
        push_probability=(0.0, 0.04),
    ),
    "high": _preset(
        link_mass_scale=(0.7, 1.3),
        link_com_offset_m=(-0.015, 0.015),
        link_inertia_scale=(0.7, 1.3),
        joint_damping_delta=(0.0, 0.06),
        joint_friction_delta=(0.0, 0.06),
        joint_armature_delta=(0.0, 0.015),
        pd_gain_scale=(0.7, 1.3),
        torque_limit_scale=(0.85, 1.15),
        foot_friction_scale=(0.5, 1.25),
        base_payload_kg=(-1.0, 2.0),
        action_latency_steps=(0, 3),
        obs_noise_scale=(0.5, 2.0),
        obs_bias_scale=(0.0, 1.5),
        push_force_n=(0.0, 15.0),
        push_probability=(0.0, 0.06),
    ),
}
"""Named DR levels: "low" is roughly the spread of a well-identified robot; "medium" doubles it, "high" triples it."""


MATCHED = "matched"
"""The level ``matched-<profile>``: DR centred on one of ``PROFILES`` (``matched``)."""
MATCHED_WIDTH = "low"
"""The preset whose range widths a matched level takes (a well-identified robot's spread)."""
MATCHED_MOTOR_HALF_WIDTH = 0.25
"""Half-width of a matched level's actuator ranges, relative to the profile's value ("low" has none)."""
MATCHED_LATENCY_HALF_WIDTH_STEPS = 1
"""Half-width of a matched level's latency range, whole control steps (clipped at 0)."""


def matched(profile: RealityProfile) -> DomainRandomization:
    """DR centred on ``profile``: every quantity DR can express, centred on the profile's value.

    Widths: each range has the width of the ``MATCHED_WIDTH`` preset's (``low``), centred on the profile
    (clipped at 0 where a range must be >= 0); the actuator dynamics +-``MATCHED_MOTOR_HALF_WIDTH`` of the
    profile's value; latency +-``MATCHED_LATENCY_HALF_WIDTH_STEPS`` steps. What DR cannot express is left
    out -- the payload (a fraction of one link's mass: no robot here to turn it into kg), stiction, the
    proxy's timestep, the ground's compliance, foot radius, slope and tiles, control-period jitter and
    quantisation -- and pushes are off (a profile has none): the upper reference of what DR can reach.
    """
    phys, loop = profile.physics, profile.loop
    centres = {
        "link_mass_scale": 1.0 + phys.mass_error,
        "link_com_offset_m": phys.com_offset_m,
        "link_inertia_scale": 1.0 + phys.inertia_error,
        "joint_damping_delta": phys.viscous_damping,
        "joint_friction_delta": phys.coulomb_friction,
        "joint_armature_delta": phys.armature_error,
        "pd_gain_scale": 1.0 + phys.pd_gain_error,
        "torque_limit_scale": phys.torque_limit_scale,
        "foot_friction_scale": 1.0 + phys.ground_friction_error,
        "obs_noise_scale": loop.noise_scale,
        "obs_bias_scale": loop.bias_scale,
    }
    ranges = {}
    for name, centre in centres.items():
        width = getattr(PRESETS[MATCHED_WIDTH], name)
        half = (width.high - width.low) / 2
        low = max(centre - half, 0.0) if _CONSTRAINTS[name].get("min_value") == 0.0 else centre - half
        ranges[name] = Range(round(low, 12), round(centre + half, 12))  # round-off out of recorded configs
    for name in MOTOR_FIELDS:
        value = float(getattr(profile.proxy, name))
        half = MATCHED_MOTOR_HALF_WIDTH * value
        ranges[name] = Range(round(value - half, 12), round(value + half, 12))
    latency = int(loop.latency_steps)
    ranges["action_latency_steps"] = Range(
        float(max(latency - MATCHED_LATENCY_HALF_WIDTH_STEPS, 0)), float(latency + MATCHED_LATENCY_HALF_WIDTH_STEPS)
    )
    return DomainRandomization(**ranges).validate(f"randomization.preset {MATCHED}-{profile.name}")


def _level(preset: object) -> DomainRandomization:
    """The DR of a level name: a preset, or ``matched-<profile>``; ParamError, one line, otherwise."""
    if isinstance(preset, str) and preset in PRESETS:
        return PRESETS[preset]
    # "-", not ":": a level names its sweep cells' folders (``matched-moderate-seed1``), and a colon
    # is not a portable file name character.
    kind, dash, name = preset.partition("-") if isinstance(preset, str) else ("", "", "")
    if kind == MATCHED and dash:
        if name not in PROFILES:
            raise ParamError(
                f"randomization.preset: unknown profile {name!r} in {preset!r} (profiles: {', '.join(PROFILES)})"
            )
        return matched(PROFILES[name])
    if kind == MATCHED:
        raise ParamError(
            f"randomization.preset: {preset!r} names no profile (matched-<profile>, profiles: {', '.join(PROFILES)})"
        )
    raise ParamError(f"randomization.preset: unknown preset {preset!r} (choose from {', '.join(PRESETS)})")


def resolve(preset: str, overrides: dict | None = None) -> DomainRandomization:
    """A level -- a preset, or ``matched-<profile>`` (``matched``) -- with ``overrides``
    (``{field: [low, high] | x}``) replacing its ranges, validated."""
    return replace(_level(preset), **_parse_ranges(overrides or {}, "randomization")).validate()
