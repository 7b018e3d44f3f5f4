"""Physics backends behind one Simulator interface (see base.py)."""

from pipeline.sim.base import JointState, Simulator, UnsupportedParamError

BACKENDS = ("mujoco", "pybullet", "pinocchio")
"""The backends that parity compares; 'proxy' (Pinocchio through a reality profile) builds on the last."""

_batch_threads = 0
"""MuJoCo batch threads when a caller asks for 0 (see :func:`set_batch_threads`)."""


def set_batch_threads(threads: int) -> None:
    """The MuJoCo batch thread count of this process's simulators built with ``threads=0`` (0: all
    cores). A sweep worker sets its share of the cores: two processes whose batches each start one
    thread per core wait on each other's thread barriers (a 2-thread batch ran ~6x slower beside one
    busy process on 2 cores), and the results are the same at any count."""
    global _batch_threads
    _batch_threads = threads


def simulator_class(backend: str) -> type[Simulator]:
    """The Simulator class of a backend by name; engines are imported only when asked for."""
    if backend == "mujoco":
        from pipeline.sim.mujoco_backend import MujocoSimulator

        return MujocoSimulator
    if backend == "pybullet":
        from pipeline.sim.pybullet_backend import PybulletSimulator

        return PybulletSimulator
    if backend == "pinocchio":
        from pipeline.sim.pinocchio_backend import PinocchioSimulator

        return PinocchioSimulator
    if backend == "proxy":
        from pipeline.sim.proxy_backend import ProxySimulator

        return ProxySimulator
    raise ValueError(f"unknown backend {backend!r}; choose from {', '.join((*BACKENDS, 'proxy'))}")


def make_simulator(backend: str, robot, num_envs: int, profile=None, threads: int = 0) -> Simulator:
    """Build a backend by name.

    ``profile``: the proxy's RealityProfile (nominal by default), which it applies whole -- its
    physics and proxy terms; the loop terms go to the task environment. Other backends take none.
    ``threads``: MuJoCo's batch thread pool (0: :func:`set_batch_threads`'s count, all cores unless
    set; results are bit-identical at any count).
    """
    cls = simulator_class(backend)
    if backend == "proxy":
        from randomization.profiles import PROFILES

        return cls(robot, num_envs, profile or PROFILES["nominal"])
    if profile is not None:
        raise ValueError(f"the {backend} backend takes no reality profile (only 'proxy' does)")
    if backend == "mujoco":
        return cls(robot, num_envs, nthread=threads or _batch_threads)
    return cls(robot, num_envs)


__all__ = [
    "BACKENDS",
    "JointState",
    "Simulator",
    "UnsupportedParamError",
    "make_simulator",
    "set_batch_threads",
    "simulator_class",
]
