"""Tasks by name; one per shipped robot."""

from pipeline.tasks.base import StepContext, Task
from pipeline.tasks.reach import PandaReach
from pipeline.tasks.swingup import AcrobotSwingup, CartpoleSwingup

TASKS: dict[str, type[Task]] = {t.name: t for t in (CartpoleSwingup, AcrobotSwingup, PandaReach)}


def make_task(name: str, robot) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    return TASKS[name](robot)


__all__ = ["TASKS", "StepContext", "Task", "make_task"]
