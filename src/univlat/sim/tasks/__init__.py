"""The five benchmark tasks of the paper, by short name."""

from __future__ import annotations

from collections.abc import Sequence
from importlib import import_module
from pathlib import Path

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


def recorded_chunk_overrides(paths: Sequence[str | Path]) -> dict[str, int]:
    """The chunk length of the simulator task the datasets were recorded from, where that task
    sets its own (`Task.action_horizon`: a chunk longer than the expert's reaction teaches the
    policy to act before the touch it reacts to). Datasets that are not simulator recordings
    say nothing; recordings of tasks with different chunks cannot share one model."""
    from univlat.data.report import recorded_task

    tasks = {str(p): t for p in paths if (t := recorded_task(p)) is not None}
    if not tasks:
        return {}
    chunks = {path: make_task(task).action_horizon for path, task in tasks.items()}
    if len(set(chunks.values())) > 1:
        said = "; ".join(f"{path} ({tasks[path]}) " + (f"{n} tokens" if n else "the preset's")
                         for path, n in chunks.items())
        raise ValueError(f"--data: the recordings' tasks predict different chunks ({said}); "
                         "pass --set head.action_horizon=N to train them together")
    horizon = next(iter(chunks.values()))
    return {} if horizon is None else {"head.action_horizon": horizon}


__all__ = ["TASKS", "Task", "TaskResult", "make_task", "recorded_chunk_overrides",
           "task_chunk_overrides"]
