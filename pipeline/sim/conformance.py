"""Contact conformance: a legged robot in every engine, check by check, before any gap is reported.

Parity (``parity.py``) proves the fixed-base interface; this suite does the same for a floating base
and ground contact, where engines genuinely differ. Each check is a row: the measured value per
engine (or per pair), its tolerance and why that tolerance. A cross-engine check on which the engines
disagree beyond it is *not* loosened: when the disagreement has a known physical cause (``CAUSES``)
the row says ``disagree`` with that cause -- it is the sim-to-sim contact gap this project exists to
show -- and otherwise ``FAIL``. Per-engine checks fail outright, except where an engine's contact
model itself departs from the ideal law the check states (``ENGINE_CAUSES``: MuJoCo's soft friction
near the friction angle); force balance, drift and the joint limit have no such excuse.

Checks (``run_conformance``):
1. free fall: base and joint accelerations at random airborne states and joint torques, no contact;
   relative error as parity's (a): MuJoCo-Pinocchio <= 1e-6 (exact rigid-body algorithms on the same
   inertias), with PyBullet <= 1e-3 (its acceleration is read from a step). Joint Coulomb friction is
   left out here: at these speeds it is set-valued on light links; the rollouts below include it.
2. standing: started upright on the ground in the stand pose, PD plus the static gravity feedforward
   (``standing.stand_targets``), 2 s: sum of normal forces = m g within 1 % in every engine (the
   robot is at rest: anything else is a force-reporting or a balance bug); horizontal drift <= 1 cm;
   base height within 2 mm across engines (the GUIDE's probe measured 1.0 mm MuJoCo-Pinocchio; with
   this project's MuJoCo settings a resting foot sinks 2-3 mm, see CAUSES).
3. drop: the same, released 5 cm above the ground: settled base height within 10 mm across engines
   (a probe measured 6 mm; see CAUSES).
4. friction onset: a tilted ground (``set_ground_slope``) with foot friction mu = 0.4 (low enough
   that the stance slides before it tips), holding the stance with the feedforward for that slope:
   at 0.98 atan(mu) it must hold (the feet's mean downhill slip < 5 mm from 0.25 s to 1.5 s; the
   feet, not the base, which also sways on its PD legs), at 1.02 atan(mu) it must slide (> 20 mm;
   rigid Coulomb gives g (sin a - mu cos a) (1.5^2 - 0.25^2) / 2 = 89 mm): the onset within 2 %.
5. joint limit: the calf of one leg driven 0.2 rad past its limit while airborne (started 10 m up,
   so no contact within the 1 s), penetration per engine within ``LIMIT_PENETRATION``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.sim import BACKENDS, make_simulator
from pipeline.sim.base import BaseState, JointState
from pipeline.sim.standing import foot_points_w, stand_start, stand_targets
from randomization import ParamBatch, PhysicsParams
from robots import Robot

FD_TOLERANCE = {"pinocchio": 1e-6, "pybullet": 1e-3}
"""Relative free-fall acceleration error against MuJoCo, by the other engine (parity's numbers)."""
FORCE_TOLERANCE = 0.01
DRIFT_TOLERANCE_M = 0.01
STAND_HEIGHT_TOLERANCE_M = 0.002
DROP_HEIGHT_TOLERANCE_M = 0.010
FRICTION_MU = 0.4
ONSET_MARGIN = 0.02
HOLD_TRAVEL_M = 0.005
SLIDE_TRAVEL_M = 0.020
LIMIT_PRESS_RAD = 0.2
"""The PD target past the limit: 6 N·m at kp 30, a quarter of the hip's torque limit."""
LIMIT_PENETRATION = {"mujoco": 1e-1, "pybullet": 5e-2, "pinocchio": 1e-9}
"""rad past the limit under that press: MuJoCo's soft limit yields statically, (1 - d) / d * a / k
past it for the acceleration a the press gives (on a light airborne calf a is large: 0.15 rad under
a 0.5 rad press); Bullet's limit row exists only at or past the limit, so a light joint pushed back
inside by ERP overshoots for a step (0.043 rad on the calf, tests/sim/test_limits.py); Pinocchio's
is rigid."""

CAUSES: dict[str, str] = {
    "standing height": (
        "MuJoCo's contacts are soft (its default solref 0.02 s, solimp 0.9-0.95): a resting foot sinks "
        "until the constraint's spring carries its load, 2-3 mm on the Go1 and the A1; Bullet's ERP-corrected and the proxy's rigid contacts hold "
        "the sphere on the surface (Bullet's stance also creeps about 0.2 mm/s: its PGS stops early on "
        "the joint-friction rows)"
    ),
    "drop height": (
        "rigid Coulomb contact (Pinocchio, Bullet) keeps the tangential forces locked in at landing, "
        "so the legs stay splayed as they landed; MuJoCo's soft contact lets them creep out and the "
        "stance settles lower"
    ),
}
"""Known physical causes of a cross-engine disagreement, by check."""
ENGINE_CAUSES: dict[tuple[str, str], str] = {
    ("friction hold -2%", "mujoco"): (
        "MuJoCo's contacts are soft: the feet share the load by how far each sinks, not as the rigid "
        "statics of the feedforward assume, and its friction is a soft constraint that creeps near the "
        "cone's edge (impratio 100 slows it, mjcf.py); at 98 % of the friction angle a lightly loaded "
        "foot passes its cone (measured on the A1 in its zero pose: 11 mm in 1.25 s; the rigid engines hold)"
    ),
}
"""Known departures of one engine's contact model from a per-engine check's ideal law, by (check, engine)."""


@dataclass(frozen=True)
class ConformanceRow:
    check: str
    engine: str
    """An engine, or 'a vs b' for a cross-engine comparison."""
    measured: float
    tolerance: float
    unit: str
    reason: str
    """Why this tolerance."""
    cross_engine: bool = False
    cause: str = ""
    """A known physical cause (``CAUSES``, ``ENGINE_CAUSES``), printed when the row is beyond its tolerance."""
    detail: str = ""
    """The values compared, in words (a cross-engine row's per-engine values)."""

    @property
    def within(self) -> bool:
        return bool(np.isfinite(self.measured) and self.measured <= self.tolerance)

    @property
    def status(self) -> str:
        if self.within:
            return "pass"
        return "disagree" if self.cause else "FAIL"


@dataclass
class _Episode:
    """What a standing-type run measured in one engine."""

    height_m: float
    drift_m: float
    travel_x_m: float
    load_ratio: float
    """Sum of normal forces / (m g cos slope) - 1, averaged over the last 0.2 s."""
    slip_x_m: float
    """The feet's mean downhill (+x) travel after the first 0.25 s (landing and settling excluded)."""


def _run_stand(
    backend: str, robot: Robot, duration_s: float, height_offset_m: float = 0.0, slope_rad: float = 0.0, mu=None
) -> _Episode:
    sim = make_simulator(backend, robot, 1)
    try:
        if mu is not None:
            params = PhysicsParams(foot_friction_scale={f: mu / robot.ground_friction for f in robot.foot_names})
            sim.set_params(ParamBatch.from_params(robot, params, 1))
        if slope_rad:
            sim.set_ground_slope(np.array([slope_rad]))
        start = stand_start(robot, 1, height_offset_m)
        sim.reset(start)
        targets = stand_targets(robot, slope_rad)[None]
        steps = round(duration_s / robot.control_dt_s)
        tail = max(1, round(0.2 / robot.control_dt_s))
        settled = round(0.25 / robot.control_dt_s)
        loads = []
        for k in range(steps):
            sim.step(targets)
            if k >= steps - tail:
                loads.append(float(sim.foot_contacts().normal_force_n.sum()))
            if k == settled - 1:
                feet_settled = foot_points_w(robot, sim.state())[0]
        final = sim.state()
        end = final.base
    finally:
        sim.close()
    weight = robot.mass_kg * 9.81 * math.cos(slope_rad)
    moved = end.pos_w[0, :2] - start.base.pos_w[0, :2]
    return _Episode(
        height_m=float(end.pos_w[0, 2]),
        drift_m=float(np.linalg.norm(moved)),
        travel_x_m=float(moved[0]),
        load_ratio=float(abs(np.mean(loads) / weight - 1.0)),
        slip_x_m=float(np.mean(foot_points_w(robot, final)[0, :, 0] - feet_settled[:, 0])),
    )


def airborne_states(robot: Robot, n: int, rng: np.random.Generator, speed: float = 2.0) -> JointState:
    """Random states within the joint limits (5 % margin), any orientation, moving (joint and base
    angular speeds up to ``speed``), 5-6 m above the ground: no foot can reach it within a step."""
    lower, upper = robot.position_limits()
    lower = np.where(np.isfinite(lower), lower, -np.pi)
    upper = np.where(np.isfinite(upper), upper, np.pi)
    margin = 0.05 * (upper - lower)
    pos = rng.uniform(lower + margin, upper - margin, size=(n, robot.n_joints))
    vel = rng.uniform(-speed, speed, size=(n, robot.n_joints))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    base = BaseState(
        np.column_stack([rng.uniform(-1, 1, size=(n, 2)), rng.uniform(5.0, 6.0, size=n)]),
        quat,
        rng.uniform(-1.0, 1.0, size=(n, 3)),
        rng.uniform(-speed, speed, size=(n, 3)),
    )
    return JointState(pos, vel, base)


def free_fall_rows(robot: Robot, backends: tuple[str, ...], samples: int, seed: int) -> list[ConformanceRow]:
    rng = np.random.default_rng([seed, 1])
    state = airborne_states(robot, samples, rng)
    torque = np.zeros((samples, robot.n_joints))
    torque[:, robot.actuated_index] = rng.uniform(-0.2, 0.2, size=(samples, len(robot.actuated))) * np.array(
        robot.torque_limit
    )
    no_friction = PhysicsParams(joint_friction_delta={j.name: -j.friction for j in robot.joints})
    acc = {}
    for backend in backends:
        sim = make_simulator(backend, robot, samples)
        sim.set_params(ParamBatch.from_params(robot, no_friction, samples))
        acc[backend] = sim.forward_dynamics(state, torque)
        sim.close()
    rows = []
    ref = acc["mujoco"]
    scale = np.maximum(np.abs(ref).max(axis=1), 1.0)
    for backend in backends:
        if backend == "mujoco":
            continue
        error = float(np.max(np.abs(acc[backend] - ref).max(axis=1) / scale))
        rows.append(
            ConformanceRow(
                "free-fall accel",
                f"mujoco vs {backend}",
                error,
                FD_TOLERANCE[backend],
                "relative",
                "exact rigid-body algorithms on the same inertias"
                if backend == "pinocchio"
                else "PyBullet's acceleration is read from one step",
            )
        )
    return rows


def _cross_rows(check: str, values: dict[str, float], tolerance: float, reason: str) -> list[ConformanceRow]:
    names = list(values)
    rows = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            rows.append(
                ConformanceRow(
                    check,
                    f"{a} vs {b}",
                    abs(values[a] - values[b]),
                    tolerance,
                    "m",
                    reason,
                    cross_engine=True,
                    cause=CAUSES.get(check, ""),
                    detail=f"{a} {values[a]:.4f} m, {b} {values[b]:.4f} m",
                )
            )
    return rows


def standing_rows(robot: Robot, backends: tuple[str, ...]) -> tuple[list[ConformanceRow], dict[str, float]]:
    runs = {b: _run_stand(b, robot, 2.0) for b in backends}
    rows = []
    for b, run in runs.items():
        rows.append(
            ConformanceRow(
                "standing load", b, run.load_ratio, FORCE_TOLERANCE, "relative", "at rest the feet carry m g"
            )
        )
        rows.append(
            ConformanceRow(
                "standing drift", b, run.drift_m, DRIFT_TOLERANCE_M, "m", "a balanced stance holds its place"
            )
        )
    heights = {b: run.height_m for b, run in runs.items()}
    rows += _cross_rows(
        "standing height",
        heights,
        STAND_HEIGHT_TOLERANCE_M,
        "the same stance on the same ground (the GUIDE's probe: 1.0 mm MuJoCo-Pinocchio)",
    )
    return rows, heights


def drop_rows(robot: Robot, backends: tuple[str, ...]) -> tuple[list[ConformanceRow], dict[str, float]]:
    heights = {b: _run_stand(b, robot, 2.0, height_offset_m=0.05).height_m for b in backends}
    rows = _cross_rows(
        "drop height", heights, DROP_HEIGHT_TOLERANCE_M, "the same landing; a probe measured 6 mm between models"
    )
    return rows, heights


def friction_rows(robot: Robot, backends: tuple[str, ...]) -> list[ConformanceRow]:
    onset = math.atan(FRICTION_MU)
    rows = []
    for b in backends:
        hold = _run_stand(b, robot, 1.5, slope_rad=(1 - ONSET_MARGIN) * onset, mu=FRICTION_MU)
        slide = _run_stand(b, robot, 1.5, slope_rad=(1 + ONSET_MARGIN) * onset, mu=FRICTION_MU)
        rows.append(
            ConformanceRow(
                "friction hold -2%",
                b,
                abs(hold.slip_x_m),
                HOLD_TRAVEL_M,
                "m",
                f"below atan(mu = {FRICTION_MU}) Coulomb friction holds",
                cause=ENGINE_CAUSES.get(("friction hold -2%", b), ""),
            )
        )
        # Expressed as a shortfall so that "within tolerance" reads the same way: 0 when it slid far enough.
        rows.append(
            ConformanceRow(
                "friction slide +2%",
                b,
                max(0.0, SLIDE_TRAVEL_M - slide.slip_x_m),
                0.0,
                "m short",
                f"above atan(mu = {FRICTION_MU}) it slides, {SLIDE_TRAVEL_M * 1e3:.0f} mm or more in 1.5 s",
            )
        )
    return rows


def limit_rows(robot: Robot, backends: tuple[str, ...]) -> list[ConformanceRow]:
    idx = list(robot.actuated_index)
    lower, upper = robot.position_limits()
    limited = [j for j in idx if math.isfinite(upper[j])]
    if not limited or robot.actuator_kind != "pd":
        return []
    joint = limited[-1]
    command = np.array(robot.default_pose)[robot.actuated_index]
    command[idx.index(joint)] = upper[joint] + LIMIT_PRESS_RAD
    rows = []
    for b in backends:
        sim = make_simulator(b, robot, 1)
        pos = np.array([robot.default_pose])
        sim.reset(JointState(pos, np.zeros_like(pos), BaseState.at_rest(np.array([[0.0, 0.0, 10.0]]))))
        depth = []
        for _ in range(round(1.0 / robot.control_dt_s)):
            sim.step(command[None])
            depth.append(sim.state().joint_pos[0, joint] - upper[joint])
        sim.close()
        rows.append(
            ConformanceRow(
                f"joint limit ({robot.joint_names[joint]})",
                b,
                max(0.0, max(depth)),
                LIMIT_PENETRATION[b],
                "rad past",
                "each engine's own limit: soft (MuJoCo), ERP (Bullet), rigid (Pinocchio)",
            )
        )
    return rows


def run_conformance(
    robot: Robot, backends: tuple[str, ...] = BACKENDS, samples: int = 16, seed: int = 0
) -> list[ConformanceRow]:
    if not robot.floating_base:
        from robots import RobotError

        raise RobotError(f"robot '{robot.name}' is fixed-base: its interface check is `python -m pipeline parity`")
    rows = free_fall_rows(robot, backends, samples, seed)
    rows += standing_rows(robot, backends)[0]
    rows += drop_rows(robot, backends)[0]
    rows += friction_rows(robot, backends)
    rows += limit_rows(robot, backends)
    return rows


def format_table(robot: Robot, rows: list[ConformanceRow]) -> str:
    lines = [
        f"contact conformance: {robot.name} ({robot.mass_kg:.2f} kg, {len(robot.feet)} feet)",
        f"{'check':<32} {'engine':<22} {'measured':>10} {'tolerance':>10} {'unit':<9} result   why",
    ]
    for r in rows:
        lines.append(
            f"{r.check:<32} {r.engine:<22} {r.measured:>10.3g} {r.tolerance:>10.3g} {r.unit:<9} {r.status:<8} {r.reason}"
            + (f" ({r.detail})" if r.detail else "")
        )
        if r.status == "disagree":
            lines.append(f"{'':<32} cause: {r.cause}")
    return "\n".join(lines)


def conformance_json(robot: Robot, rows: list[ConformanceRow]) -> dict:
    return {
        "robot": robot.name,
        "rows": [
            {
                "check": r.check,
                "engine": r.engine,
                "measured": r.measured,
                "tolerance": r.tolerance,
                "unit": r.unit,
                "status": r.status,
                "reason": r.reason,
                "cause": r.cause if r.status == "disagree" else "",
                "detail": r.detail,
            }
            for r in rows
        ],
    }
