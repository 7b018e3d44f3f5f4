"""MuJoCo backend: N simulations in one ``mujoco.batch.Batch`` with per-simulation model fields.

Floating-base robots (``mjcf.py`` builds their free joint, ground and foot contacts): the free joint's
qpos is [x y z qw qx qy qz] and its qvel [linear velocity, world axes; angular velocity, body axes],
both of the base frame's origin -- ``BaseState``'s conventions as they are, so the base crosses the
interface unconverted. Checked on mujoco 4.0.1 with a probe (a free body with its geom off the
origin, random pose and twist): qpos[0:3] and qpos[3:7] equal ``xpos`` and ``xquat`` (wxyz) of the
body; ``mj_objectVelocity`` of the body frame (mjOBJ_XBODY) gives qvel[0:3] as its world-frame linear
velocity and qvel[3:6] as its local-frame angular velocity; ``mj_integratePos`` moves the position by
h qvel[0:3] and the quaternion by q exp(h qvel[3:6] / 2) (right-multiplied: body axes); and in free
fall with spin, integrating qacc moved the centre of mass at exactly g. So qacc[0:3] is d/dt of
``lin_vel_w`` (the origin's acceleration, g plus the spin's centripetal terms when the COM is off the
origin) and qacc[3:6] d/dt of ``ang_vel_b``.

Uneven ground (``set_uneven_ground``, floating-base robots): a rebuilt model whose tile boxes
(``mjcf.TileField``) are shared by every simulation in shape and differ in height: each environment's
``geom_pos`` (expanded) holds the heights ``TileGround`` draws for its own index -- the terrain the proxy
computes for that index -- and ``set_const`` then rebuilds each one's bounding volumes from them. Foot
friction reaches the foot-tile contacts through the foot spheres' expanded ``geom_friction`` (their
priority decides, ``mjcf.py``), the plane beyond the field through its pairs as before. Building the
world again is cheap (64 environments: 0.04 s; 1024: 0.5 s); without the call nothing of it exists and
the flat model is built and stepped exactly as before (checked bit for bit against the previous code).

Actuator dynamics (``ParamBatch.motor_time_constant_s`` and ``torque_speed_limit``, the proxy's motor;
``proxy_backend``): while every environment has both at 0 (every config without them) nothing of this
exists -- the model's actuators are the native PD / torque ones and ``step`` is one batch call, as before
(checked bit for bit against the code before them: compiled model bytes, DR draws, episodes and two
training iterations of the cart-pole and Panda regress configs). The first ``set_params`` with either non-zero in any
environment rebuilds the model with ``mjcf``'s lagged torque motors (``motor_dynamics``) for good, carrying
the state over, and from then on ``step`` runs one physics step per batch call:

- the command law is evaluated here at every physics step, at the state the step starts from (where
  MuJoCo's native PD reads it): u = clip(kp (target - q) - kd qd, +-limit) for PD robots, clip(command,
  +-limit) for torque robots (``base.actuator_torque``), written to ctrl;
- lag: the actuator's activation is the applied torque, filtered by MuJoCo's own actuator dynamics
  (filterexact, dynprm[0] = the environment's time constant, expanded per simulation) with actearly:
  act <- act + (u - act)(1 - exp(-h / tc)), and the step applies that new act. This lags the torque,
  not the PD target: a filter on a native PD actuator's ctrl would lag only the target while kp q and
  kd qd act at once, which is not the motor the proxy models. MuJoCo integrates the lag exactly for a
  torque held over the step; the proxy steps it by backward Euler, act += h / (tc + h) (u - act), at its
  own timestep h_p (the robot's / timestep_divisor): an effective time constant of
  h_p / ln(1 + h_p / tc), e.g. 10.49 ms for tc = 10 ms at h_p = 1 ms, 10.97 ms at 2 ms (calibration's
  lag fit steps the same way at the robot's timestep). tc = 0 is no lag (MuJoCo floors it at mjMINVAL:
  the applied torque is u within round-off). A torque robot without a torque-speed limit needs no
  per-step law (its u is the command, held): its control step stays one batch call;
- torque-speed limit: MuJoCo has no torque-speed curve, but the proxy's line is a bound on the applied
  torque given the joint speed v at the step's start, which is what a force range is: before each
  physics step each environment's actuator_forcerange (expanded) becomes [-T, max(T (1 - v / v0), -T)]
  for v > 0, its mirror for v < 0 and [-T, T] at rest (T the torque limit, v0 = torque_speed_limit x
  the URDF velocity limit; no limit where either is 0). It clamps the lagged torque, as the proxy
  bounds its lagged torque: the same law, at the same point, from the same speed, per physics step
  (the proxy's at its own timestep h_p). Measured on the Panda under a PD step: MuJoCo and the proxy
  (divisor 1) agree to 2e-16 rad with the limit alone, 3e-3 rad with a 20 ms lag (4e-16 when MuJoCo's
  time constant is set to h / ln(1 + h / tc), the proxy's discretisation: the lag is the same law).

Cost: one batch call per physics step, 256 Panda environments on the shared 2 cores: 15.0 ms per
control step (10 physics steps) native against 17.6 ms for the bare calls; with the command law and
force ranges in numpy 20-40 % over native (noisy). Other backends: PyBullet and the plain Pinocchio backend refuse non-zero actuator
dynamics by name (``supported_params``); the proxy takes its own from its profile and drops a
ParamBatch's (``PhysicsTerms.compose`` rebuilds the batch from the physics fields).
"""

from __future__ import annotations

import mujoco
import mujoco.batch
import numpy as np

from pipeline.sim.base import (
    BaseState,
    FootContacts,
    JointState,
    Simulator,
    UnsupportedParamError,
    gravity_in_plane,
)
from pipeline.sim.mjcf import (
    FREE_JOINT,
    MOTOR_DYNPRM_UNSET,
    TileField,
    build_model,
    foot_geom,
    foot_pair,
    foot_sensor,
    mimic_addresses,
    tile_geom,
)
from pipeline.sim.terrain import TileGround
from randomization import ParamBatch
from randomization.params import BATCH_FIELDS, MOTOR_FIELDS
from robots import Robot


class MujocoSimulator(Simulator):
    name = "mujoco"
    supported_params = frozenset(BATCH_FIELDS)

    def __init__(self, robot: Robot, num_envs: int, nthread: int = 0):
        super().__init__(robot, num_envs)
        self._nthread = nthread
        self.motor_dynamics = False
        """Whether the model has lagged torque motors (the module docstring, "Actuator dynamics")."""
        self.tiles: TileField | None = None
        """The uneven ground's tiles (``set_uneven_ground``), None on the plane."""
        self._slope: np.ndarray | None = None
        """The slopes of ``set_ground_slope``, once it was called (a rebuilt world gets them again)."""
        self._build(build_model(robot))

    def _build(self, model: mujoco.MjModel) -> None:
        """The batch of ``model`` with its fields bound and expanded, every simulation at the model's defaults."""
        robot, num_envs, nthread = self.robot, self.num_envs, self._nthread
        self.model = model
        m = self.model
        self._qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.joint_names])
        self._dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in robot.joint_names])
        self._mimic_qpos, self._mimic_dof = mimic_addresses(m, robot)
        self._body_ids = np.array([m.body(n).id for n in robot.link_names], dtype=np.int64)
        self._act_ids = np.array([m.actuator(n).id for n in robot.actuated], dtype=np.int64)
        self.batch = mujoco.batch.Batch(m, num_envs, nthread=nthread)
        self._qpos = self.batch.bind("qpos")
        self._qvel = self.batch.bind("qvel")
        self._ctrl = self.batch.bind("ctrl")
        self._xfrc = self.batch.bind("xfrc_applied")
        # Nominal values, so parameters always apply relative to them (never compounding).
        self._nominal = {
            "body_mass": m.body_mass.copy(),
            "body_ipos": m.body_ipos.copy(),
            "body_inertia": m.body_inertia.copy(),
            "dof_damping": m.dof_damping.copy(),
            "dof_frictionloss": m.dof_frictionloss.copy(),
            "dof_armature": m.dof_armature.copy(),
        }
        self._fields = {name: self.batch.expand(name) for name in self._nominal}
        self._fields["actuator_gainprm"] = self.batch.expand("actuator_gainprm")
        self._fields["actuator_biasprm"] = self.batch.expand("actuator_biasprm")
        self._fields["actuator_forcerange"] = self.batch.expand("actuator_forcerange")
        if self.motor_dynamics:
            self._init_motors()
        if robot.floating_base:
            self._init_floating_base()
        self.batch.reset()

    def _init_floating_base(self) -> None:
        m, r = self.model, self.robot
        free = m.joint(FREE_JOINT).id
        self._base_qpos = int(m.jnt_qposadr[free])
        self._base_dof = int(m.jnt_dofadr[free])
        self._pair_ids = np.array([m.pair(foot_pair(f.link)).id for f in r.feet], dtype=np.int64)
        # Each foot's contact sensor reads [normal, tangent1, tangent2] force in the contact frame
        # (normal first, positive pushing the foot out of the ground) on the plane, its contacts' net
        # force in world axes on tiles (below); bound before the first call, so that it is refreshed by
        # every one of them.
        self._normal_adr = np.array([m.sensor_adr[m.sensor(foot_sensor(f.link)).id] for f in r.feet], dtype=np.int64)
        self._sensordata = self.batch.bind("sensordata")
        self._fields["pair_friction"] = self.batch.expand("pair_friction")
        self._gravity = self.batch.expand("opt.gravity")
        if self.tiles is not None:
            # The foot sensors sum the foot's contacts in world axes (mjcf.py): the normal is +z, the
            # sensor's force is the foot's on the world (sign flipped here).
            self._normal_adr = self._normal_adr + 2
            self._normal_sign = -1.0
            self._foot_geom_ids = np.array([m.geom(foot_geom(f.link)).id for f in r.feet], dtype=np.int64)
            self._fields["geom_friction"] = self.batch.expand("geom_friction")
            self._place_tiles()
        else:
            self._normal_sign = 1.0
        self._stepped = np.zeros(self.num_envs, dtype=bool)
        """Environments that took a physics step since their reset (their contact sensors are real)."""

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[np.ix_(ids, self._qpos_adr)] = state.joint_pos
        self._qvel[np.ix_(ids, self._dof_adr)] = state.joint_vel
        if self.robot.mimic_joints:  # derived coordinates, on their coupling (mjcf.mimic_addresses)
            self._qpos[np.ix_(ids, self._mimic_qpos)] = self.robot.mimic_positions(state.joint_pos)
            self._qvel[np.ix_(ids, self._mimic_dof)] = self.robot.mimic_velocities(state.joint_vel)
        if state.base is not None:
            a, v = self._base_qpos, self._base_dof
            self._qpos[ids, a : a + 3] = state.base.pos_w
            self._qpos[ids, a + 3 : a + 7] = state.base.quat_wxyz
            self._qvel[ids, v : v + 3] = state.base.lin_vel_w
            self._qvel[ids, v + 3 : v + 6] = state.base.ang_vel_b
        self._ctrl[ids] = 0.0
        self._xfrc[ids] = 0.0
        self.batch.forward(ids)
        if self.robot.feet:
            self._stepped[ids] = False

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        command = self._check_command(command)
        if self.motor_dynamics:
            self._step_motors(command, self._common_substeps(n_substeps))
        else:
            self._ctrl[:, self._act_ids] = command
            self.batch.step(nstep=self._common_substeps(n_substeps))  # the batch steps every simulation together
        if self.robot.feet:
            self._stepped[:] = True

    def _step_motors(self, command: np.ndarray, nstep: int) -> None:
        """``nstep`` physics steps of the lagged motors, one batch call each: the saturated command law
        into ctrl and, with a torque-speed limit, each environment's force range from its joint speed
        (the module docstring, "Actuator dynamics")."""
        idx, a = self.robot.actuated_index, self._act_ids
        q_adr, v_adr = self._qpos_adr[idx], self._dof_adr[idx]
        limit, pd = self._motor_limit, self.robot.actuator_kind == "pd"
        if not pd and not self._speed_limited:
            # A torque command is the same at every physics step: one call does the same steps.
            self._ctrl[:, a] = np.clip(command, -limit, limit)
            self.batch.step(nstep=nstep)
            return
        forcerange = self._fields["actuator_forcerange"]
        for _ in range(nstep):
            v = self._qvel[:, v_adr]
            raw = self._motor_kp * (command - self._qpos[:, q_adr]) - self._motor_kd * v if pd else command
            self._ctrl[:, a] = np.clip(raw, -limit, limit)
            if self._speed_limited:
                # The proxy's line: driving torque T (1 - |v| / v0), down to -T (braking) beyond v0;
                # against the motion the full T.
                along = np.maximum(limit * (1.0 - np.abs(v) / self._zero_torque_speed), -limit)
                forcerange[:, a, 0] = np.where(v < 0, -along, -limit)
                forcerange[:, a, 1] = np.where(v > 0, along, limit)
            self.batch.step(nstep=1)

    def apply_link_forces(self, forces_n: np.ndarray) -> None:
        # xfrc_applied acts at the body's centre of mass, in the world frame: what a push is.
        self._xfrc[:, self._body_ids, :3] = forces_n

    def state(self) -> JointState:
        base = None
        if self.robot.floating_base:
            a, v = self._base_qpos, self._base_dof
            base = BaseState(
                self._qpos[:, a : a + 3].copy(),
                self._qpos[:, a + 3 : a + 7].copy(),
                self._qvel[:, v : v + 3].copy(),
                self._qvel[:, v + 3 : v + 6].copy(),
            )
        return JointState(self._qpos[:, self._qpos_adr].copy(), self._qvel[:, self._dof_adr].copy(), base)

    def mimic_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, M) positions and velocities of ``robot.mimic_joints`` as MuJoCo has them (qpos, qvel of
        their own joints, held to the coupling by soft equalities)."""
        return self._qpos[:, self._mimic_qpos].copy(), self._qvel[:, self._mimic_dof].copy()

    def foot_contacts(self) -> FootContacts:
        """The feet's contact sensors at the last physics step. An environment reset since its last
        step reports no force: reset's forward pass ran with no command (PD targets 0), not physics
        that happened."""
        if not self.robot.feet:
            return super().foot_contacts()
        normal = np.where(self._stepped[:, None], self._normal_sign * self._sensordata[:, self._normal_adr], 0.0)
        return FootContacts(normal, normal > 0.0)

    def set_uneven_ground(self, ground: TileGround | None) -> None:
        """Tile boxes (``mjcf.TileField``: +-``mjcf.TILE_FIELD_HALF_M`` around the origin, the plane
        ``mjcf.PLANE_DROP_M`` below the lowest tile beyond it) whose tops are ``ground``'s heights for each
        environment's own index; None restores the plane. Rebuilds the model and the batch: the
        parameters of ``set_params`` and the slopes of ``set_ground_slope`` are applied again, the joint and
        base state is carried over (call ``reset`` next, as the interface says), link forces are cleared and
        foot contacts read none until the next step."""
        if not self.robot.floating_base:
            raise UnsupportedParamError(
                f"robot '{self.robot.name}' is fixed to the world: it has no ground to make uneven"
            )
        self._rebuild(None if ground is None else TileField(ground), self.motor_dynamics)

    def _rebuild(self, tiles: TileField | None, motor_dynamics: bool) -> None:
        """The model and batch built again (``tiles``, ``motor_dynamics``), with every environment's
        parameters (``self.params``) and slope applied again and its joint, base and motor state carried over."""
        model = build_model(self.robot, tiles, motor_dynamics)
        qpos, qvel = self._qpos.copy(), self._qvel.copy()
        act = self._act.copy() if self.motor_dynamics and motor_dynamics else None
        self.tiles, self.motor_dynamics = tiles, motor_dynamics
        self._build(model)
        self._apply_params(self.params, np.arange(self.num_envs))
        if self._slope is not None:
            self.set_ground_slope(self._slope)
        self._qpos[:] = qpos
        self._qvel[:] = qvel
        if act is not None:
            self._act[:] = act
        self.batch.forward()

    def _place_tiles(self) -> None:
        """Every environment's tile heights into its geom_pos; then mj_setConst, which recomputes the
        world body's bounding volumes (bvh_aabb) that MuJoCo's midphase prunes with (mjcf.py)."""
        m, tiles = self.model, self.tiles
        ids = np.array([m.geom(tile_geom(int(i), int(j))).id for i, j in tiles.index], dtype=np.int64)
        self.batch.expand("geom_pos")[:, ids, 2] = tiles.geom_z_m(np.arange(self.num_envs))
        self.batch.set_const()

    def set_ground_slope(self, slope_rad: np.ndarray) -> None:
        if not self.robot.floating_base:
            raise UnsupportedParamError(f"robot '{self.robot.name}' is fixed to the world: it has no ground to tilt")
        slope = np.broadcast_to(np.asarray(slope_rad, dtype=float), (self.num_envs,))
        self._slope = slope.copy()
        self._gravity[:] = gravity_in_plane(slope)
        self.batch.set_const()  # MjOption fields feed mj_setConst (mujoco.batch.Batch.expand)

    def set_params(self, params: ParamBatch, env_ids: np.ndarray | None = None) -> None:
        super().set_params(params, env_ids)
        for name in MOTOR_FIELDS:  # outside PARAM_FIELDS, which the base class keeps (randomization.params)
            getattr(self.params, name)[self._ids(env_ids)] = getattr(params, name)

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        if not self.motor_dynamics and any(np.any(getattr(params, name) != 0) for name in MOTOR_FIELDS):
            self._rebuild(self.tiles, motor_dynamics=True)
        r, f, nom, b, d = (
            self.robot,
            self._fields,
            self._nominal,
            self._body_ids,
            self._dof_adr,
        )
        rows = env_ids[:, None]
        f["body_mass"][rows, b] = nom["body_mass"][b] * params.link_mass_scale
        f["body_ipos"][rows, b] = nom["body_ipos"][b] + params.link_com_offset_m
        # MuJoCo holds the inertia in principal axes (body_iquat); a scalar factor keeps them.
        f["body_inertia"][rows, b] = nom["body_inertia"][b] * params.link_inertia_factor()[..., None]
        f["dof_damping"][rows, d] = params.joint_damping(r)
        f["dof_frictionloss"][rows, d] = params.joint_friction(r)
        f["dof_armature"][rows, d] = nom["dof_armature"][d] + params.joint_armature(r)
        a = self._act_ids
        limit = params.torque_limit(r)
        f["actuator_forcerange"][rows, a, 0] = -limit
        f["actuator_forcerange"][rows, a, 1] = limit
        if self.motor_dynamics:
            self._apply_motors(params, env_ids)
        elif r.actuator_kind == "pd":
            kp, kd = params.kp(r), params.kd(r)
            f["actuator_gainprm"][rows, a, 0] = kp
            f["actuator_biasprm"][rows, a, 1] = -kp
            f["actuator_biasprm"][rows, a, 2] = -kd
        if r.feet:
            # An explicit pair's friction is the contact's, uncombined: exactly mu per foot, isotropic.
            mu = params.foot_friction(r)
            f["pair_friction"][rows, self._pair_ids, 0] = mu
            f["pair_friction"][rows, self._pair_ids, 1] = mu
            if self.tiles is not None:
                # Foot/tile contacts take the foot geom's friction (its priority, mjcf.py), both tangents.
                f["geom_friction"][rows, self._foot_geom_ids, 0] = mu
        # Masses, inertias and armature feed mj_setConst's derived constants.
        self.batch.set_const(env_ids)

    def _init_motors(self) -> None:
        """The lagged motors' per-environment fields and the command law's arrays, at the model's
        nominal until ``_apply_motors`` writes them (``_rebuild`` applies every environment's next)."""
        r, shape = self.robot, (self.num_envs, len(self.robot.actuated))
        self._fields["actuator_dynprm"] = self.batch.expand("actuator_dynprm")
        self._fields["actuator_dynprm"][:, self._act_ids, 0] = MOTOR_DYNPRM_UNSET
        self._act = self.batch.bind("act")
        self._motor_kp = np.tile(np.asarray(r.kp, dtype=float), (self.num_envs, 1))
        self._motor_kd = np.tile(np.asarray(r.kd, dtype=float), (self.num_envs, 1))
        self._motor_limit = np.tile(np.asarray(r.torque_limit, dtype=float), (self.num_envs, 1))
        self._zero_torque_speed = np.full(shape, np.inf)
        self._speed_limited = False

    def _apply_motors(self, params: ParamBatch, env_ids: np.ndarray) -> None:
        """The lagged motors' parameters of ``env_ids``: time constants into dynprm, and the command
        law's gains, limits and zero-torque speeds that ``_step_motors`` reads."""
        r, a = self.robot, self._act_ids
        self._fields["actuator_dynprm"][env_ids[:, None], a, 0] = params.motor_time_constant_s
        if r.actuator_kind == "pd":
            self._motor_kp[env_ids], self._motor_kd[env_ids] = params.kp(r), params.kd(r)
        self._motor_limit[env_ids] = params.torque_limit(r)
        velocity = np.array([j.velocity_limit for j in r.joints], dtype=float)[r.actuated_index]
        # 0 (none) in the limit or in a URDF without a velocity limit: no torque-speed limit, as in the proxy.
        v0 = params.torque_speed_limit * velocity
        self._zero_torque_speed[env_ids] = np.where(v0 > 0, v0, np.inf)
        self._speed_limited = bool(np.isfinite(self._zero_torque_speed).any())

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        self._check_state(state, self.num_envs)
        base = state.base
        # A floating base: its six accelerations first (qacc of the free joint, see the module docstring).
        dofs = self._dof_adr if base is None else np.r_[np.arange(self._base_dof, self._base_dof + 6), self._dof_adr]
        qacc = np.empty((self.num_envs, len(dofs)))
        for i in range(self.num_envs):
            model = self.batch.get_model(i)
            model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ACTUATION
            if base is not None:
                model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
            data = mujoco.MjData(model)
            data.qpos[self._qpos_adr] = state.joint_pos[i]
            data.qvel[self._dof_adr] = state.joint_vel[i]
            if self.robot.mimic_joints:
                data.qpos[self._mimic_qpos] = self.robot.mimic_positions(state.joint_pos[i : i + 1])[0]
                data.qvel[self._mimic_dof] = self.robot.mimic_velocities(state.joint_vel[i : i + 1])[0]
            if base is not None:
                a, v = self._base_qpos, self._base_dof
                data.qpos[a : a + 7] = np.r_[base.pos_w[i], base.quat_wxyz[i]]
                data.qvel[v : v + 6] = np.r_[base.lin_vel_w[i], base.ang_vel_b[i]]
            data.qfrc_applied[self._dof_adr] = joint_torque[i]
            mujoco.mj_forward(model, data)
            qacc[i] = data.qacc[dofs]
        return qacc

    def engine_model(self, env: int) -> mujoco.MjModel:
        """Environment ``env``'s model with its parameters, for read-back in tests."""
        return self.batch.get_model(env)
