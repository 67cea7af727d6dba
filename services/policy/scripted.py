"""Scripted policies: a task's scripted operator as a no-model policy (`compvla-policy serve --policy scripted`).

Only the erase task has one so far (`WipePlan`); any other task is answered with a clear
"no scripted policy for task X yet" status. numpy and `shared` only: no torch.

The erase script works from the observed TCP pose only (no hidden sim state): from the pose of
the first observation of an episode it lowers the eraser 5 cm onto the board and wipes along
base +x, soft along the TCP z axis (k_p = 200 N/m) with a virtual displacement of 4 cm into
the board, i.e. about 8 N of pressing force: the paper's directional compliance and force
modulation. Its reference is absolute (the plan's pose at the observation time, not the
measured pose), so tracking lag under friction does not accumulate from chunk to chunk.
"""

from __future__ import annotations

import numpy as np

from shared import chunks, se3

HORIZON, DT = 25, 0.1
DESCENT_M, DESCENT_S = 0.05, 2.0  # the task starts the eraser 5 cm above the board
PRESS_S = 0.6  # then the virtual displacement grows: the pressing force ramps in
SWEEP_M, SWEEP_S = 0.24, 7.0  # along base +x, over the letters
K = np.array([30.0, 30.0, 30.0, 200.0, 500.0, 500.0])  # soft along d (the contact axis)
D = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.04])  # 4 cm into the board, along TCP z (down)
GRIPPER = 0.04


def smooth(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


class WipePlan:
    """The reference TCP pose as a function of time since the start, from the first observed pose."""

    def __init__(self, T0: np.ndarray, t0_ns: int) -> None:
        self.T0, self.t0_ns = T0, t0_ns

    def pose(self, t_ns: int) -> np.ndarray:
        t = (t_ns - self.t0_ns) / 1e9
        T = self.T0.copy()
        T[2, 3] -= DESCENT_M * smooth(t / DESCENT_S)
        T[0, 3] += SWEEP_M * smooth((t - DESCENT_S - PRESS_S) / SWEEP_S)
        return T

    def displacement(self, t_ns: int) -> np.ndarray:
        """Zero while the eraser comes down onto the board (touch without impact), then pressing."""
        t = (t_ns - self.t0_ns) / 1e9
        return D * smooth((t - DESCENT_S) / PRESS_S)

    def chunk_arrays(self, obs_ns: int) -> dict[str, np.ndarray]:
        """The chunk of the plan at observation time `obs_ns` (the server builds the MotionChunk)."""
        knots = [self.pose(obs_ns + int(i * DT * 1e9)) for i in range(HORIZON + 1)]
        return {
            "start": knots[0],
            "twists": chunks.twists_through(knots, DT),
            "gripper": np.full(HORIZON, GRIPPER),
            "stiffness": np.tile(K, (HORIZON, 1)),
            "displacement": np.stack([self.displacement(obs_ns + int(i * DT * 1e9)) for i in range(1, HORIZON + 1)]),
            "dt": DT,
        }


SCRIPTS = {"erase": WipePlan}


class ScriptedBackend:
    """The serve backend of `--policy scripted`: one plan per episode, started at its first observation."""

    name = "scripted"
    device = "cpu"
    cameras: tuple[str, ...] = ()  # works from the TCP pose alone
    needs_instruction = False

    def __init__(self) -> None:
        self._plan: WipePlan | None = None
        self._task = ""

    def check_task(self, task: str) -> str | None:
        if task not in SCRIPTS:
            known = ", ".join(sorted(SCRIPTS))
            return f"no scripted policy for task {task or '(none)'!r} yet (scripted tasks: {known})"
        return None

    def start_episode(self, task: str, instruction: str) -> None:
        self._task, self._plan = task, None

    def warmup(self) -> None:
        return None

    def policy_name(self) -> str:
        return f"scripted:{self._task}"

    def infer(self, obs) -> dict[str, np.ndarray]:
        if self._plan is None:
            self._plan = SCRIPTS[self._task](se3.pose_to_matrix(obs.state.tcp_pose), obs.state.stamp_ns)
        return self._plan.chunk_arrays(obs.state.stamp_ns)
