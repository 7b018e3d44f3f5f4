"""A legged robot standing still: where its base is, and the PD targets that hold it there.

Engine-neutral (Pinocchio kinematics and statics on the robot's physics URDF), so every backend is
started and commanded identically by the conformance suite and by the tests.

- ``stand_height_m``: the base height at which, upright and in the stand pose (``robot.default_pose``),
  the lowest foot sphere just touches the ground plane z = 0.
- ``stand_targets``: PD targets that hold the stand pose against gravity with the feet carrying the
  weight. PD alone has to sag to make its torque (at kp 30, kd 1 the Go1 sags 80-90 mm in MuJoCo
  and Pinocchio alike, GUIDE section 7), so the static torque tau_ff is folded into the target:
  target = q_stand + tau_ff / kp gives kp (target - q) = tau_ff at q = q_stand. tau_ff balances the
  generalised gravity g(q) with foot forces f: the base rows J_b^T f = g_b fix the net wrench the feet
  must carry (six equations); each foot's force at its sphere's lowest point, all with the same friction
  ratio, minimum norm otherwise (see ``standing_torque``), and tau_ff = g_j - J_j^T f.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.sim.base import BaseState, JointState, gravity_in_plane
from robots import Robot, RobotError


class _Statics:
    """The robot's free-flyer Pinocchio model with its feet as frames, at the stand pose."""

    def __init__(self, robot: Robot):
        if not robot.floating_base or not robot.feet:
            raise RobotError(f"robot '{robot.name}' has no floating base and feet to stand on")
        self.robot = robot
        self.model = pin.buildModelFromXML(robot.urdf.physics_urdf, pin.JointModelFreeFlyer())
        self.data = self.model.createData()
        self.q_idx = np.array([self.model.idx_qs[self.model.getJointId(n)] for n in robot.joint_names])
        self.v_idx = np.array([self.model.idx_vs[self.model.getJointId(n)] for n in robot.joint_names])
        self.foot_frames = [self.model.getFrameId(f.link) for f in robot.feet]

    def q(self, height_m: float) -> np.ndarray:
        q = pin.neutral(self.model)  # upright: identity quaternion (xyzw, w last)
        q[2] = height_m
        q[self.q_idx] = self.robot.default_pose
        return q

    def foot_centres_m(self, q: np.ndarray) -> np.ndarray:
        """(F, 3) world positions of the foot spheres' centres."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return np.array(
            [
                self.data.oMf[fid].act(np.array(foot.centre_m))
                for fid, foot in zip(self.foot_frames, self.robot.feet, strict=True)
            ]
        )


def stand_height_m(robot: Robot) -> float:
    """Base height (m) of the upright stand pose with the lowest foot sphere touching z = 0."""
    statics = _Statics(robot)
    centres = statics.foot_centres_m(statics.q(0.0))
    radii = np.array([f.radius_m for f in robot.feet])
    return float(-np.min(centres[:, 2] - radii))


def stand_start(robot: Robot, n: int, height_offset_m: float = 0.0) -> JointState:
    """N upright robots at rest in the stand pose, feet on the ground (or ``height_offset_m`` above it)."""
    pos = np.tile([0.0, 0.0, stand_height_m(robot) + height_offset_m], (n, 1))
    joints = np.tile(np.array(robot.default_pose), (n, 1))
    return JointState(joints, np.zeros_like(joints), BaseState.at_rest(pos))


def _contact_jacobian(statics: _Statics, q: np.ndarray) -> np.ndarray:
    """(3F, nv) Jacobian of the feet's contact points (the sphere bottoms), world axes."""
    model, data = statics.model, statics.data
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    rows = []
    for fid, foot in zip(statics.foot_frames, statics.robot.feet, strict=True):
        jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        # The ground pushes at the sphere's lowest point, not at the frame: v_p = v_o + w x r_op.
        offset = data.oMf[fid].rotation @ np.array(foot.centre_m) - np.array([0.0, 0.0, foot.radius_m])
        rows.append(jac[:3] - pin.skew(offset) @ jac[3:])
    return np.vstack(rows)


def standing_torque(robot: Robot, slope_rad: float = 0.0) -> np.ndarray:
    """(J,) static joint torques holding the stand pose with the feet on the ground (canonical order),
    under gravity tilted by ``slope_rad`` (see ``Simulator.set_ground_slope``).

    Each foot's force is f_i = (-tan(slope) n_i, y_i, n_i): every foot carries the same friction
    ratio, tan(slope), the least any split can ask of the worst foot (so the stance holds up to the
    friction angle). A plain minimum-norm split gives every foot the same tangential force instead,
    and on a slope the lightly loaded feet slip first: PyBullet and MuJoCo slid at 0.98 atan(mu)."""
    statics = _Statics(robot)
    model, data = statics.model, statics.data
    model.gravity.linear = gravity_in_plane(np.array([slope_rad]))[0]
    q = statics.q(stand_height_m(robot))
    gravity = pin.computeGeneralizedGravity(model, data, q)
    jacobian = _contact_jacobian(statics, q)
    feet = len(robot.feet)
    # f = B u with u = (n_1, y_1, ..., n_F, y_F): the normal and lateral load of each foot.
    basis = np.zeros((3 * feet, 2 * feet))
    for i in range(feet):
        basis[3 * i : 3 * i + 3, 2 * i] = [-np.tan(slope_rad), 0.0, 1.0]
        basis[3 * i + 1, 2 * i + 1] = 1.0
    base = slice(0, 6)
    loads = np.linalg.pinv(jacobian[:, base].T @ basis) @ gravity[base]
    torque_v = gravity - jacobian.T @ (basis @ loads)
    return torque_v[statics.v_idx]


def stand_targets(robot: Robot, slope_rad: float = 0.0) -> np.ndarray:
    """(A,) PD targets for the actuated joints: the stand pose plus the static torque / kp."""
    if robot.actuator_kind != "pd":
        raise RobotError(f"robot '{robot.name}' is not PD-actuated: it has no position targets to stand with")
    idx = robot.actuated_index
    kp = np.array(robot.kp)
    if np.any(kp <= 0):
        raise RobotError(f"robot '{robot.name}' has a zero kp: PD cannot hold its stand pose")
    return np.array(robot.default_pose)[idx] + standing_torque(robot, slope_rad)[idx] / kp


def foot_points_w(robot: Robot, state: JointState) -> np.ndarray:
    """(N, F, 3) world positions of the feet's lowest points (sphere centre - r z) at ``state``: where
    each foot touches level ground. Engine-neutral, from the canonical state alone."""
    statics = _Statics(robot)
    out = np.empty((state.num_envs, len(robot.feet), 3))
    radii = np.array([[0.0, 0.0, f.radius_m] for f in robot.feet])
    for i in range(state.num_envs):
        q = pin.neutral(statics.model)
        q[:3] = state.base.pos_w[i]
        w, x, y, z = state.base.quat_wxyz[i]
        q[3:7] = [x, y, z, w]  # Pinocchio's free flyer stores the quaternion xyzw
        q[statics.q_idx] = state.joint_pos[i]
        out[i] = statics.foot_centres_m(q) - radii
    return out
