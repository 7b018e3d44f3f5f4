"""The reality proxy: Pinocchio rigid-body dynamics driven through a reality profile.

The proxy takes the whole profile and applies two of its three groups itself, so a proxy is
never built with half a profile:
- the physics terms (``PhysicsTerms``: inertial errors, friction, damping, armature, PD gain and
  torque-limit errors) compose onto whatever parameters it is given (``set_params``, relative to
  the training simulator's nominal, as everywhere), and onto nominal at construction;
- the proxy terms (``ProxyTerms``), what no training simulator here models:
- an unmodelled payload: a point mass composed into the payload link's inertia;
- stiction: a joint at rest holds up to stiction_ratio x its Coulomb friction (sliding friction
  stays the plain level), resolved by the same stop-within-a-step rule, so it never chatters;
- a torque-speed limit, the line of a voltage-limited motor: torque in the direction of motion
  falls linearly from the saturation limit at rest to 0 at torque_speed_limit x the URDF velocity
  limit (the zero-torque speed) and below 0 beyond it (back-EMF brakes the joint); torque against
  the motion (braking) stays available up to the saturation limit;
- first-order motor lag between the commanded and the applied torque;
- its own integration timestep (robot timestep / timestep_divisor), PD computed at that rate;
- for legged robots, the proxy's contact model: the Pinocchio backend's rigid frictional contacts
  (one NCP with the joints' friction and limits, ``pinocchio_backend``), with the profile's ground:
  a normal compliance (a foot sinks contact_compliance_m_per_n per newton it carries), every foot
  sphere's radius + foot_radius_error_m, the ground tilted by ground_slope_rad on top of any slope
  the caller sets (``set_ground_slope``), and uneven ground of square tiles (``GROUND_TILE_M``)
  with heights uniform in +-ground_step_height_m, a fixed terrain per environment
  (``terrain.TileGround``). Fixed-base robots ignore these terms.
The loop terms (latency, control-period jitter, sensor noise, bias and quantisation) act on the
command and observation streams, in the task environment (they are properties of the loop, not of
physics): pass ``profile.loop`` to it.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.sim.base import JointState
from pipeline.sim.pinocchio_backend import PinocchioSimulator
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch
from randomization.profiles import GROUND_TILE_M, RealityProfile
from robots import Robot, RobotError

REST_SPEED = 1e-3
"""rad/s or m/s below which a joint counts as at rest (stiction applies)."""


class ProxySimulator(PinocchioSimulator):
    name = "proxy"

    def __init__(self, robot: Robot, num_envs: int, profile: RealityProfile):
        profile = profile.validate()
        terms = profile.proxy
        super().__init__(
            robot,
            num_envs,
            timestep_divisor=terms.timestep_divisor,
            foot_radius_error_m=terms.foot_radius_error_m,
            contact_compliance_m_per_n=terms.contact_compliance_m_per_n,
        )
        self.profile = profile
        if robot.floating_base:
            if terms.ground_step_height_m > 0:
                self.set_uneven_ground(TileGround(GROUND_TILE_M, terms.ground_step_height_m))
            self.set_ground_slope(np.zeros(num_envs))
        link = profile.proxy.payload_link_name(robot)
        if link not in robot.link_names:
            raise RobotError(f"profile {profile.name}: payload_link '{link}' is not a massive link of '{robot.name}'")
        self._payload_link = robot.link_names.index(link)
        velocity = np.array([j.velocity_limit for j in robot.joints])[robot.actuated_index]
        # A URDF without velocity limits (0) gets no torque-speed limit.
        zero_torque_speed = np.where(velocity > 0, profile.proxy.torque_speed_limit * velocity, np.inf)
        if profile.proxy.torque_speed_limit == 0:
            zero_torque_speed[:] = np.inf
        self._speed_limited = bool(np.isfinite(zero_torque_speed).any())
        self._zero_torque_speed_v = np.full(self.model.nv, np.inf)
        """Per dof (v-order, rad/s or m/s): the speed at which no driving torque is left."""
        self._zero_torque_speed_v[self._v_idx[robot.actuated_index]] = zero_torque_speed
        self._motor = np.zeros((num_envs, self.model.nv))
        """Applied torque per dof (v-order), lagging the commanded one."""
        # The parent applied plain nominal parameters; now the profile's world: its physics terms
        # on nominal, and the payload.
        self.set_params(ParamBatch.nominal(robot, num_envs))

    def set_ground_slope(self, slope_rad: np.ndarray) -> None:
        """Tilt the ground by ``slope_rad`` (N,) plus the profile's ground_slope_rad."""
        slope = np.broadcast_to(np.asarray(slope_rad, dtype=float).reshape(-1), (self.num_envs,))
        super().set_ground_slope(slope + self.profile.proxy.ground_slope_rad)

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        """Set the joint state of ``env_ids`` and clear their motor lag (applied torque 0)."""
        super().reset(state, env_ids)
        self._motor[self._ids(env_ids)] = 0.0

    def set_params(self, params: ParamBatch, env_ids: np.ndarray | None = None) -> None:
        """Apply ``params`` (relative to nominal) with the profile's physics terms on top; ``self.params``
        then holds the parameters in effect, which is what the environment's observers read."""
        super().set_params(self.profile.physics.compose(params), env_ids)

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        """The Pinocchio models at ``params``, plus the payload: a point mass of
        payload_mass_fraction x the payload link's mass at its COM + payload_offset_m."""
        super()._apply_params(params, env_ids)
        fraction = self.profile.proxy.payload_mass_fraction
        if fraction == 0:
            return
        mass = params.link_mass_kg(self.robot)[:, self._payload_link]
        com = params.link_com_m(self.robot)[:, self._payload_link]
        jid, placement = self._link_frames[self._payload_link]
        for k, i in enumerate(env_ids):
            point = pin.Inertia(fraction * mass[k], self.profile.proxy.payload_position_m(com[k]), np.zeros((3, 3)))
            for model in (self._models[i], self._implicit[i]):
                model.inertias[jid] = model.inertias[jid] + placement.act(point)
            self._datas[i] = self._models[i].createData()

    def _friction_bound(self, i: int, v: np.ndarray) -> np.ndarray:
        """The friction level, x stiction_ratio on dofs at rest (|v| < REST_SPEED)."""
        at_rest = np.abs(v) < REST_SPEED
        return np.where(at_rest, self.profile.proxy.stiction_ratio, 1.0) * self._friction_v[i]

    def _actuator(self, i: int, command_v: np.ndarray, pos_v: np.ndarray, v: np.ndarray, dt: float) -> np.ndarray:
        """The Pinocchio actuator law (saturated), first-order motor lag, then the torque-speed limit
        on the applied torque."""
        torque = super()._actuator(i, command_v, pos_v, v, dt)
        tc = self.profile.proxy.motor_time_constant_s
        if tc > 0:
            self._motor[i] += dt / (tc + dt) * (torque - self._motor[i])
            torque = self._motor[i].copy()
        if self._speed_limited:
            torque = self._speed_limit(i, torque, v)
        return torque

    def _speed_limit(self, i: int, torque: np.ndarray, v: np.ndarray) -> np.ndarray:
        """``torque`` (v-order) within what a voltage-limited motor can apply at speed ``v``.

        The line of a DC motor at its supply voltage: the most torque it gives in the direction of
        motion is T (1 - |v| / v0) (T the saturation limit, v0 the zero-torque speed), since
        back-EMF leaves less voltage to push current with the motion. Beyond v0 that bound is
        negative: back-EMF exceeds the supply, current reverses and the motor brakes whatever the
        command (down to -T, at 2 v0). Torque against the motion is what a motor brakes with: it
        stays available up to the saturation limit.
        The first version capped both directions by clip(1 - |v| / v0, 0, 1): above v0 a joint had no
        torque at all, even to slow down, and the Panda's joints ran away to 13-45x their URDF
        velocity limit under constant PD targets of default +-1 rad (moderate and severe profiles;
        15x under severe at +0.3 rad). Cutting only the driving side at 0 still let the arm's
        coupling fling joints to 2-4x; with the line no joint passes 1.6 v0 there
        (tests/sim/test_limits.py prints the numbers).
        The bound acts on the applied torque, after the lag: it is a limit of the motor, not of the
        command, so no lagged torque drives past it.
        """
        limit = self._limit_v[i]
        along = np.maximum(limit * (1.0 - np.abs(v) / self._zero_torque_speed_v), -limit)
        direction = np.sign(v)
        # At rest (v = 0) the bound is the saturation limit either way, already applied.
        return np.where(direction != 0, direction * np.minimum(direction * torque, along), torque)
