"""Scripted policies: a task's scripted plan as a no-model policy (`compvla-policy serve --policy scripted`).

The plans (`services/policy/plans.py`, `SCRIPTS`) see what a policy sees: the RobotState and,
for the tasks with objects to find, the SceneObjects of `…/scene/objects`. numpy and `shared`
only: no torch.
"""

from __future__ import annotations

from shared.episode import BackendBase, Observation, PlannedChunk

from .plans import SCRIPTS

__all__ = ["SCRIPTS", "ScriptedBackend"]


class ScriptedBackend(BackendBase):
    """The serve backend of `--policy scripted`: one plan per episode, started at its first
    observation; it works from the TCP pose and the scene objects (no cameras, no instruction)."""

    name = "scripted"

    def __init__(self) -> None:
        self._plan = None
        self._task = ""

    def needs_scene(self, task: str) -> bool:
        """Whether the task's plan works from the scene objects (…/scene/objects) too."""
        return task in SCRIPTS and SCRIPTS[task].needs_scene

    def check_task(self, task: str) -> str | None:
        if task not in SCRIPTS:
            known = ", ".join(sorted(SCRIPTS))
            return f"no scripted policy for task {task or '(none)'!r} yet (scripted tasks: {known})"
        return None

    def start_episode(self, task: str, instruction: str, selected=None, seed: int | None = None) -> None:
        self._task, self._plan = task, None

    def policy_name(self) -> str:
        return f"scripted:{self._task}"

    def infer(self, obs: Observation) -> PlannedChunk:
        if self._plan is None:
            if self.needs_scene(self._task) and obs.scene is None:
                raise ValueError(f"no scene objects yet: the scripted {self._task} policy plans from …/scene/objects")
            self._plan = SCRIPTS[self._task].start(obs)
        return self._plan.chunk(obs)
