"""`replay:DATASET`: replay converted demonstrations as MotionChunks (the ablations' and the eval's
reference policy, no model).

The dataset is a LeRobot dataset in the `shared.dataset` layout (what `compvla-recorder convert`
writes). Per episode the backend takes the 10 Hz reference trajectory of the demonstration:
the TCP poses of ``observation.state``, the gripper width and the compliance labels k and d of
``action`` (`shared.dataset.unpack_action`). A chunk is that trajectory sampled at the
observation time plus i dt, time-indexed from the episode's first observation (like the
scripted operator: an absolute reference, so tracking lag does not accumulate); poses between
frames are interpolated along the screw between them, k and d linearly. After the last frame
it holds the last pose, k and d.

Which demonstration: `select(i, task)` gives the task's demonstration i mod N (N: those of the
task; all of them when the metadata names no task) for the i-th evaluation episode, with its
scene (the ``seed`` and ``task`` of `shared.dataset.EPISODES_META`), so the sim is reset to the
scene the demonstration was recorded in; `start_episode(task, instruction, selected=demo)`
replays it. Served over zenoh (`compvla-policy serve
--policy replay:DIR`), each started episode takes the next demonstration of its task; start
the task with that demonstration's seed (`compvla-policy serve` logs it).

Reads the parquet files with pyarrow (no torch): data/**/*.parquet, the columns
``episode_index``, ``frame_index``, ``observation.state`` and ``action``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared import chunks, se3
from shared.dataset import (
    ACTION_KEY,
    DT,
    FPS,
    STATE_KEY,
    labels_per_frame,
    pose_from_state,
    read_episodes_meta,
    read_frames,
)
from shared.episode import BackendBase, Observation, PlannedChunk
from shared.messages import CHUNK_HORIZON

log = logging.getLogger("compvla.policy")
SETTLE_S = 1.0  # after the last frame, `exhausted` waits this long (the last pose is held)


@dataclass
class Demonstration:
    index: int  # episode_index in the dataset
    task: str  # sim task name ("" when the metadata does not say)
    seed: int | None  # scene seed of the recording
    poses: np.ndarray  # (N, 4, 4) TCP poses at FPS
    gripper: np.ndarray  # (N,) commanded gripper width of each step's pose
    stiffness: np.ndarray  # (N, 6)
    displacement: np.ndarray  # (N, 6)

    @property
    def duration_s(self) -> float:
        return (len(self.poses) - 1) * DT

    def _at(self, t: float) -> tuple[int, float]:
        """Frame index i and fraction s of time t: between frame i and i + 1 (clamped to the ends)."""
        x = min(max(t / DT, 0.0), len(self.poses) - 1.0)
        i = min(int(x), len(self.poses) - 2) if len(self.poses) > 1 else 0
        return i, x - i

    def pose(self, t: float) -> np.ndarray:
        if len(self.poses) == 1:
            return self.poses[0].copy()
        i, s = self._at(t)
        return se3.interpolate_pose(self.poses[i], self.poses[i + 1], s)

    def values(self, t: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(k, d, gripper) at t, linear between frames."""
        if len(self.poses) == 1:
            return self.stiffness[0], self.displacement[0], float(self.gripper[0])
        i, s = self._at(t)
        lerp = lambda a: (1.0 - s) * a[i] + s * a[i + 1]  # noqa: E731
        return lerp(self.stiffness), lerp(self.displacement), float(lerp(self.gripper))


def _read_frames(root: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """episode_index -> (states (N, 13), actions (N, 26)) in frame order."""
    try:
        frames = read_frames(root)
    except ValueError as exc:
        raise ValueError(f"replay:{exc}") from None
    return {e: (f[STATE_KEY], f[ACTION_KEY]) for e, f in frames.items()}


def load_demonstrations(path: str | Path) -> list[Demonstration]:
    """Every episode of the dataset at `path`, in episode order (a clear ValueError when it is not one)."""
    root = Path(path)
    if not root.is_dir():
        raise ValueError(f"replay:{path}: no such dataset directory")
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise ValueError(f"replay:{path}: no meta/info.json: not a LeRobot dataset")
    fps = json.loads(info_path.read_text()).get("fps")
    if fps != FPS:
        raise ValueError(f"replay:{path}: recorded at {fps} fps; the replay expects {FPS} (shared/dataset.py)")
    meta = {int(m["episode_index"]): m for m in read_episodes_meta(root) if "episode_index" in m}
    demos = []
    for e, (states, actions) in sorted(_read_frames(root).items()):
        poses, _ = pose_from_state(states)
        # action t holds the gripper, k and d of frame t + 1: each frame's pose with its own values
        lab = labels_per_frame(float(states[0, 12]), actions)
        m = meta.get(e, {})
        seed = m.get("seed")
        demos.append(
            Demonstration(
                e,
                str(m.get("task", "")),
                None if seed is None else int(seed),
                poses,
                lab["gripper"],
                lab["stiffness"],
                lab["displacement"],
            )
        )
    if not demos:
        raise ValueError(f"replay:{path}: the dataset has no episodes")
    return demos


class ReplayBackend(BackendBase):
    """The serve backend of `--policy replay:DATASET`: the demonstration is the plan (no cameras,
    no instruction, no scene objects)."""

    name = "replay"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.demos = load_demonstrations(path)
        self._task = ""
        self._next: dict[str, int] = {}  # task -> how many episodes of it were started (serve mode)
        self.demo: Demonstration | None = None
        self._t0_ns: int | None = None

    # -- choosing the demonstration ----------------------------------------------------------
    def _of_task(self, task: str) -> list[Demonstration]:
        return [d for d in self.demos if not d.task or not task or d.task == task]

    def select(self, episode: int, task: str = "") -> Demonstration:
        """The demonstration the `episode`-th evaluation episode of `task` replays (its demonstration
        number `episode` mod N, N those of the task), for `start_episode(..., selected=)`; reset
        the sim to its `seed`."""
        candidates = self._of_task(task) or self.demos
        return candidates[episode % len(candidates)]

    # -- the backend interface ---------------------------------------------------------------
    def check_task(self, task: str) -> str | None:
        if not self._of_task(task):
            have = ", ".join(sorted({d.task for d in self.demos})) or "(none)"
            return f"replay:{self.path} has no demonstration of task {task or '(none)'!r} (it has: {have})"
        return None

    def start_episode(
        self, task: str, instruction: str, selected: Demonstration | None = None, seed: int | None = None
    ) -> None:
        """Replays `selected` (from `select`), else the task's next demonstration (serve mode)."""
        if selected is not None:
            self.demo = selected
        else:
            candidates = self._of_task(task) or self.demos
            n = self._next.get(task, 0)
            self._next[task] = n + 1
            self.demo = candidates[n % len(candidates)]
            log.info(
                "replaying",
                extra={"episode_index": self.demo.index, "task": self.demo.task, "seed": self.demo.seed},
            )
        self._task, self._t0_ns = task, None

    def policy_name(self) -> str:
        return f"replay:{self.path.name}" + (f"/{self.demo.index}" if self.demo is not None else "")

    def exhausted(self, stamp_ns: int) -> bool:
        """True once the demonstration is over (plus SETTLE_S): nothing more will happen."""
        if self.demo is None or self._t0_ns is None:
            return False
        return (stamp_ns - self._t0_ns) / 1e9 > self.demo.duration_s + SETTLE_S

    def infer(self, obs: Observation) -> PlannedChunk:
        if self.demo is None:
            self.start_episode(obs.task, obs.instruction)
        if self._t0_ns is None:
            self._t0_ns = obs.state.stamp_ns
        t = (obs.state.stamp_ns - self._t0_ns) / 1e9
        demo = self.demo
        knots = [demo.pose(t + i * DT) for i in range(CHUNK_HORIZON + 1)]
        values = [demo.values(t + i * DT) for i in range(1, CHUNK_HORIZON + 1)]
        return PlannedChunk(
            start=knots[0],
            twists=chunks.twists_through(knots, DT),
            dt=DT,
            gripper=np.array([v[2] for v in values]),
            stiffness=np.stack([v[0] for v in values]),
            displacement=np.stack([v[1] for v in values]),
        )
