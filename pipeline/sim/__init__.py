"""Physics backends behind one Simulator interface (see base.py)."""

from pipeline.sim.base import JointState, Simulator, UnsupportedParamError

BACKENDS = ("mujoco", "pybullet", "pinocchio")


def make_simulator(backend: str, robot, num_envs: int, profile=None) -> Simulator:
    """Build a backend by name ('proxy' takes a RealityProfile); engines are imported only when asked for."""
    if backend == "mujoco":
        from pipeline.sim.mujoco_backend import MujocoSimulator

        return MujocoSimulator(robot, num_envs)
    if backend == "pybullet":
        from pipeline.sim.pybullet_backend import PybulletSimulator

        return PybulletSimulator(robot, num_envs)
    if backend == "pinocchio":
        from pipeline.sim.pinocchio_backend import PinocchioSimulator

        return PinocchioSimulator(robot, num_envs)
    if backend == "proxy":
        from pipeline.sim.proxy_backend import ProxySimulator
        from randomization.profiles import PROFILES

        return ProxySimulator(robot, num_envs, profile or PROFILES["nominal"])
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS)}")


__all__ = [
    "BACKENDS",
    "JointState",
    "Simulator",
    "UnsupportedParamError",
    "make_simulator",
]
