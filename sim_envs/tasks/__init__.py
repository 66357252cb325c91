"""Assembly task registry: task name -> AssemblyTask subclass."""

from sim_envs.tasks.base import AssemblyTask
from sim_envs.tasks.cabinet import CabinetTask
from sim_envs.tasks.lamp import LampTask
from sim_envs.tasks.one_leg import OneLegTask
from sim_envs.tasks.round_table import RoundTableTask

TASKS: dict[str, type[AssemblyTask]] = {
    OneLegTask.name: OneLegTask,
    LampTask.name: LampTask,
    RoundTableTask.name: RoundTableTask,
    CabinetTask.name: CabinetTask,
}


def make_task(name: str) -> AssemblyTask:
    if name not in TASKS:
        raise ValueError(f"Unknown task {name!r}; valid tasks: {tuple(TASKS)}")
    return TASKS[name]()


__all__ = ["TASKS", "AssemblyTask", "make_task"]
