"""The paper's tasks (Section 5.1). Each one builds its objects, places the arm, scores the episode."""

from services.sim.tasks.base import Task
from services.sim.tasks.cup_dispense import CupDispenseTask
from services.sim.tasks.erase import EraseTask
from services.sim.tasks.pick_place import PickPlaceTask
from services.sim.tasks.pivot import PivotTask

# In the paper's order; error messages list them in this order too.
TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (EraseTask, PivotTask, CupDispenseTask, PickPlaceTask)}


def task_class(name: str) -> type[Task]:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}") from None
