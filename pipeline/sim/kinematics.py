"""Engine-neutral forward kinematics from the URDF (Pinocchio), on canonical joint positions.

Tasks need link positions (an end effector, a pendulum tip) in every backend alike; computing them
from the canonical state and the one URDF keeps tasks away from engine handles.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from robots.model import Robot


class PointKinematics:
    """World position of a fixed point on a link, for batches of canonical joint positions."""

    def __init__(self, robot: Robot, link: str, point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)):
        self.model = pin.buildModelFromXML(robot.urdf.physics_urdf)
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(link, pin.FrameType.BODY)
        if self.frame >= self.model.nframes:
            raise ValueError(f"robot '{robot.name}' has no link '{link}'")
        self.point = np.asarray(point_m, dtype=np.float64)
        ids = [self.model.getJointId(n) for n in robot.joint_names]
        self._q_idx = np.array([self.model.idx_qs[i] for i in ids])
        self._continuous = np.array([self.model.nqs[i] == 2 for i in ids])
        self._last_key: bytes | None = None
        self._last = np.empty((0, 3))

    def __call__(self, joint_pos: np.ndarray) -> np.ndarray:
        """(N, J) canonical positions -> (N, 3) world positions (the last answer is reused for the
        same positions: a task asks for them for its reward, observation and success alike)."""
        key = joint_pos.tobytes()
        if key == self._last_key:
            return self._last.copy()
        out = self._compute(joint_pos)
        self._last_key, self._last = key, out
        return out.copy()

    def _compute(self, joint_pos: np.ndarray) -> np.ndarray:
        out = np.empty((joint_pos.shape[0], 3))
        q = pin.neutral(self.model)
        for i, pos in enumerate(joint_pos):
            for k, (iq, cont) in enumerate(zip(self._q_idx, self._continuous, strict=True)):
                if cont:
                    q[iq], q[iq + 1] = np.cos(pos[k]), np.sin(pos[k])
                else:
                    q[iq] = pos[k]
            pin.forwardKinematics(self.model, self.data, q)
            placement = pin.updateFramePlacement(self.model, self.data, self.frame)
            out[i] = placement.act(self.point)
        return out
