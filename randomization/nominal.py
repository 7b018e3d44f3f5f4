"""A calibrated training nominal: domain randomisation drawn on top of fitted physical parameters.

``calibrate`` writes what it fits as a PhysicsParams JSON (relative to the robot's URDF nominal,
links and joints by name). Training on it (config ``[randomization] nominal = "params.json"``)
composes every episode's DR draw onto it -- scales multiply, deltas and offsets add, as a reality
profile's ``PhysicsTerms.compose`` does -- so the distribution is centred on the calibrated world
and the result is still relative to the URDF nominal (applying it twice never compounds).

``OnNominal`` is that distribution: it stands in for a ``DomainRandomization`` wherever one is
drawn (``TaskEnv`` reads ``sample_params``, ``sample_latency`` and the loop ranges; only the physics
draw changes), so the environment, the rollout and every backend stay as they are. Without a
nominal nothing wraps the distribution (``on_nominal(dr, None) is dr``): today's code path.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from randomization.distributions import DomainRandomization
from randomization.params import MOTOR_FIELDS, NEUTRAL, PARAM_FIELDS, ParamBatch, ParamError, PhysicsParams

if TYPE_CHECKING:
    from robots import Robot


def compose(nominal: ParamBatch, draw: ParamBatch) -> ParamBatch:
    """``draw`` (N environments, relative to nominal) on top of ``nominal`` (1 or N environments):
    a scale field multiplies, a delta or offset field adds. Composing a neutral draw gives exactly
    ``nominal`` (x * 1.0 == x, x + 0.0 == x). The actuator dynamics (``MOTOR_FIELDS``) are the
    draw's: a calibrated nominal (PhysicsParams) holds none of them."""
    out = {}
    for name in PARAM_FIELDS:
        base, value = getattr(nominal, name), getattr(draw, name)
        out[name] = base + value if NEUTRAL[name] == 0.0 else base * value
    for name in MOTOR_FIELDS:
        out[name] = np.broadcast_to(getattr(draw, name), out["pd_gain_scale"].shape).copy()
    return ParamBatch(**out)


def read_nominal(path: Path, robot: Robot) -> PhysicsParams:
    """The PhysicsParams JSON at ``path`` checked against ``robot`` (its link and joint names, and a
    calibrate folder's own robot when the file sits in one); ParamError, one line naming the file."""
    path = Path(path)
    if not path.is_file():
        raise ParamError(f"{path}: no such file (a calibrated nominal is calibrate's params.json)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ParamError(f"{path}: not JSON ({exc.__class__.__name__}: {str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ParamError(f"{path}: expected the PhysicsParams JSON object, got {type(data).__name__}")
    try:
        params = PhysicsParams.from_dict(data)
        ParamBatch.from_params(robot, params, 1)  # every name is the robot's, every value applicable
    except ParamError as exc:
        raise ParamError(f"{path}: {exc}") from None
    fitted_on = _calibrated_robot(path.parent / "summary.json")
    if fitted_on is not None and fitted_on != robot.name:
        raise ParamError(f"{path}: calibrated for robot '{fitted_on}', not '{robot.name}'")
    return params


def _calibrated_robot(summary: Path) -> str | None:
    """The robot a calibrate folder's summary.json names, or None (not a calibrate folder)."""
    try:
        data = json.loads(summary.read_text())
    except (OSError, ValueError):
        return None
    return data.get("robot") if isinstance(data, dict) and isinstance(data.get("robot"), str) else None


@dataclass(frozen=True)
class OnNominal:
    """``randomization`` drawn on top of ``nominal``: the physics draw composed onto it (``compose``),
    every other range and draw (latency, noise, bias, pushes) the distribution's own, in the same
    order from the same generator, so episodes stay paired with an uncalibrated run."""

    randomization: DomainRandomization
    nominal: PhysicsParams

    def sample_params(self, robot: Robot, n: int, rng: np.random.Generator) -> ParamBatch:
        draw = self.randomization.sample_params(robot, n, rng)
        batch = compose(ParamBatch.from_params(robot, self.nominal, 1), draw)
        batch.validate(robot)
        return batch

    def __getattr__(self, name: str):
        # The ranges and sample_latency the environment reads. Guarded: unpickling (evaluate's
        # process pool) looks attributes up before the fields exist, which would recurse.
        if name.startswith("__") or name in ("randomization", "nominal"):
            raise AttributeError(name)
        return getattr(self.randomization, name)


def on_nominal(randomization: DomainRandomization, nominal: PhysicsParams | None) -> DomainRandomization | OnNominal:
    """``randomization`` centred on ``nominal``; ``randomization`` itself when there is none."""
    return randomization if nominal is None else OnNominal(randomization, nominal)
