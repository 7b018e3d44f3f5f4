"""Tasks by name: generic ones that read what they need from the robot description (``reach``:
any fixed-base PD arm with a ``[reach]`` table), and robot-specific ones (``panda_reach`` is the
Panda's instance of ``reach``, kept under the name the shipped configs use)."""

from pipeline.tasks.base import StepContext, Task
from pipeline.tasks.locomotion import QuadrupedVelocity
from pipeline.tasks.reach import PandaReach, Reach
from pipeline.tasks.swingup import AcrobotSwingup, CartpoleSwingup

TASKS: dict[str, type[Task]] = {
    t.name: t for t in (CartpoleSwingup, AcrobotSwingup, PandaReach, Reach, QuadrupedVelocity)
}


def make_task(name: str, robot) -> Task:
    """The task ``name`` for ``robot``; ValueError for an unknown name, RobotError (a ValueError)
    for a robot the task cannot drive."""
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    return TASKS[name](robot)


__all__ = ["TASKS", "StepContext", "Task", "make_task"]
