"""The paper's tasks (Section 5.1). Each one builds its objects, places the arm, scores the episode."""

from services.sim.tasks.base import Task
from services.sim.tasks.erase import EraseTask
from services.sim.tasks.pivot import PivotTask

TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (EraseTask, PivotTask)}


def task_class(name: str) -> type[Task]:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(sorted(TASKS))}") from None
