"""The five benchmark tasks of the paper, by short name."""

from __future__ import annotations

from importlib import import_module

from univlat.sim.tasks.base import Task, TaskResult

TASKS: dict[str, str] = {
    "backtap": "univlat.sim.tasks.backtap:BackTapWalking",
    "sweeping": "univlat.sim.tasks.sweeping:TableSweeping",
    "basket": "univlat.sim.tasks.basket:BasketLoading",
    "hugging": "univlat.sim.tasks.hugging:HumanRobotHugging",
    "cleanup": "univlat.sim.tasks.cleanup:ComposedCleanup",
}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; choose from {sorted(TASKS)}")
    module, cls = TASKS[name].split(":")
    return getattr(import_module(module), cls)()


def task_chunk_overrides(task: str) -> dict[str, int]:
    """The stand-in's chunk length where the task sets its own (`Task.action_horizon`). A
    released base keeps its horizon: its action head was pretrained at that length."""
    horizon = make_task(task).action_horizon
    return {} if horizon is None else {"head.action_horizon": horizon}


__all__ = ["TASKS", "Task", "TaskResult", "make_task", "task_chunk_overrides"]
