"""Physics backends behind one Simulator interface (see base.py)."""

from pipeline.sim.base import JointState, Simulator, UnsupportedParamError

BACKENDS = ("mujoco", "pybullet", "pinocchio")


def make_simulator(backend: str, robot, num_envs: int) -> Simulator:
    """Build a backend by name; engines are imported only when asked for."""
    if backend == "mujoco":
        from pipeline.sim.mujoco_backend import MujocoSimulator

        return MujocoSimulator(robot, num_envs)
    if backend == "pybullet":
        from pipeline.sim.pybullet_backend import PybulletSimulator

        return PybulletSimulator(robot, num_envs)
    if backend == "pinocchio":
        from pipeline.sim.pinocchio_backend import PinocchioSimulator

        return PinocchioSimulator(robot, num_envs)
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")


__all__ = [
    "BACKENDS",
    "JointState",
    "Simulator",
    "UnsupportedParamError",
    "make_simulator",
]
