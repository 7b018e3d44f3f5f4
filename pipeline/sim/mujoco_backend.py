"""MuJoCo backend: N simulations in one ``mujoco.batch.Batch`` with per-simulation model fields."""

from __future__ import annotations

import mujoco
import mujoco.batch
import numpy as np

from pipeline.sim.base import JointState, Simulator
from pipeline.sim.mjcf import build_model
from randomization import ParamBatch
from robots import Robot


class MujocoSimulator(Simulator):
    name = "mujoco"

    def __init__(self, robot: Robot, num_envs: int, nthread: int = 0):
        super().__init__(robot, num_envs)
        self.model = build_model(robot)
        m = self.model
        self._qpos_adr = np.array([m.jnt_qposadr[m.joint(n).id] for n in robot.joint_names])
        self._dof_adr = np.array([m.jnt_dofadr[m.joint(n).id] for n in robot.joint_names])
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
        self.batch.reset()

    def reset(self, state: JointState, env_ids: np.ndarray | None = None) -> None:
        ids = self._ids(env_ids)
        self._check_state(state, len(ids))
        self.batch.reset(ids, stage=mujoco.mjtStage.mjSTAGE_NONE)
        self._qpos[np.ix_(ids, self._qpos_adr)] = state.joint_pos
        self._qvel[np.ix_(ids, self._dof_adr)] = state.joint_vel
        self._ctrl[ids] = 0.0
        self._xfrc[ids] = 0.0
        self.batch.forward(ids)

    def step(self, command: np.ndarray, n_substeps: int | np.ndarray | None = None) -> None:
        self._ctrl[:, self._act_ids] = self._check_command(command)
        self.batch.step(nstep=self._common_substeps(n_substeps))  # the batch steps every simulation together

    def apply_link_forces(self, forces_n: np.ndarray) -> None:
        # xfrc_applied acts at the body's centre of mass, in the world frame: what a push is.
        self._xfrc[:, self._body_ids, :3] = forces_n

    def state(self) -> JointState:
        return JointState(self._qpos[:, self._qpos_adr].copy(), self._qvel[:, self._dof_adr].copy())

    def _apply_params(self, params: ParamBatch, env_ids: np.ndarray) -> None:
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
        if r.actuator_kind == "pd":
            kp, kd = params.kp(r), params.kd(r)
            f["actuator_gainprm"][rows, a, 0] = kp
            f["actuator_biasprm"][rows, a, 1] = -kp
            f["actuator_biasprm"][rows, a, 2] = -kd
        # Masses, inertias and armature feed mj_setConst's derived constants.
        self.batch.set_const(env_ids)

    def forward_dynamics(self, state: JointState, joint_torque: np.ndarray) -> np.ndarray:
        self._check_state(state, self.num_envs)
        qacc = np.empty_like(state.joint_pos)
        for i in range(self.num_envs):
            model = self.batch.get_model(i)
            model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_ACTUATION
            data = mujoco.MjData(model)
            data.qpos[self._qpos_adr] = state.joint_pos[i]
            data.qvel[self._dof_adr] = state.joint_vel[i]
            data.qfrc_applied[self._dof_adr] = joint_torque[i]
            mujoco.mj_forward(model, data)
            qacc[i] = data.qacc[self._dof_adr]
        return qacc

    def engine_model(self, env: int) -> mujoco.MjModel:
        """Environment ``env``'s model with its parameters, for read-back in tests."""
        return self.batch.get_model(env)
