"""The episode contract between a policy backend and the runtimes that run it.

`compvla-policy serve` (services/policy/serve.py), `compvla eval` (services/cli/eval.py) and
`compvla-recorder demos` (services/recorder/demos.py, lockstep.py) run episodes; this module is
what they share, each part written once:

- `PlannedChunk`: what every policy backend plans at an observation (start pose, body twists,
  dt, gripper, stiffness, displacement), checked when it is made, and `to_motion_chunk`, the one
  way it becomes the MotionChunk on the wire (shared.messages, docs/architecture.md).
- `Observation`: what a backend sees. `PolicyBackend`: what a backend offers, the required part
  and the optional capabilities (`needs_scene`, `select`, `exhausted`, `camera_size`, ...)
  declared with their defaults on `BackendBase`, so that no caller looks a capability up by name.
- `Acknowledgements` and `EpisodeStart`: the start handshake. A task started with a task id runs
  once the scene's owner (the sim, or a controller with a scene) reports it `running`; states and
  scene objects stamped before that acknowledgement come from before the reset and are never
  planned from, whatever order they arrive in.

numpy and shared only: no torch (the scripted policy, the eval and the recorder import this).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import OrderedDict
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np

from shared import chunks, limits, se3
from shared.messages import MAX_HORIZON, MotionChunk, RobotState, SceneObjects, TaskStatus

# --- the planned chunk ------------------------------------------------------------------------


def _array(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"PlannedChunk.{name}: not a numeric array ({exc})") from None
    if arr.shape != shape:
        raise ValueError(f"PlannedChunk.{name}: shape {arr.shape}, expected {shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"PlannedChunk.{name}: non-finite values (NaN or inf)")
    return arr


@dataclass(frozen=True, slots=True)
class PlannedChunk:
    """A backend's plan at one observation, in the MotionChunk's frames and units.

    `start` (4, 4): the TCP pose of knot 0 (at the observation); `twists` (T, 6): the body twist
    held over step i; `dt` (s): the step; `gripper` (T,) m; `stiffness` (T, 6): diagonal k in the
    compliance frames, >= 0; `displacement` (T, 6): virtual displacement d in the TCP frame.
    Arrays become float64; a wrong shape, a non-finite number, a negative stiffness or a bad dt
    is a ValueError naming the field."""

    start: np.ndarray
    twists: np.ndarray
    dt: float
    gripper: np.ndarray
    stiffness: np.ndarray
    displacement: np.ndarray

    def __post_init__(self) -> None:
        twists = np.asarray(self.twists, dtype=float)
        if twists.ndim != 2 or not 1 <= len(twists) <= MAX_HORIZON:
            raise ValueError(f"PlannedChunk.twists: shape {twists.shape}, expected (T, 6) with 1 <= T <= {MAX_HORIZON}")
        T = len(twists)
        dt = float(self.dt)
        if not (math.isfinite(dt) and 0.0 < dt <= 10.0):
            raise ValueError(f"PlannedChunk.dt: must be in (0, 10] s, got {self.dt!r}")
        start = _array("start", self.start, (4, 4))
        if np.abs(start[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-9:
            raise ValueError(f"PlannedChunk.start: not a homogeneous transform (last row {start[3].tolist()})")
        stiffness = _array("stiffness", self.stiffness, (T, 6))
        if stiffness.min() < 0.0:
            raise ValueError(f"PlannedChunk.stiffness: must be non-negative (N/m, Nm/rad), got {stiffness.min():.4g}")
        checked = {
            "start": start,
            "twists": _array("twists", twists, (T, 6)),
            "dt": dt,
            "gripper": _array("gripper", self.gripper, (T,)),
            "stiffness": stiffness,
            "displacement": _array("displacement", self.displacement, (T, 6)),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @property
    def horizon(self) -> int:
        return len(self.twists)

    def replace(self, **changes: Any) -> PlannedChunk:
        """A new chunk with `changes` (checked again); this one is left as it is."""
        return replace(self, **changes)


def to_motion_chunk(
    plan: PlannedChunk, *, seq: int, stamp_ns: int, obs_stamp_ns: int, task_id: str, policy: str
) -> MotionChunk:
    """The MotionChunk of `plan`: poses integrated from the start pose (shared.chunks.from_twists)."""
    return chunks.from_twists(
        plan.start,
        plan.twists,
        plan.dt,
        seq=seq,
        stamp_ns=stamp_ns,
        obs_stamp_ns=obs_stamp_ns,
        task_id=task_id,
        policy=policy,
        gripper=plan.gripper,
        stiffness=plan.stiffness,
        displacement=plan.displacement,
    )


# --- where a learned chunk starts -------------------------------------------------------------

# How far the reference carried on from the previous chunk may lie from the measured TCP before a
# chunk starts from the measured pose instead (a blocked arm, a hold, a new episode).
ANCHOR_MAX_M = 0.05  # m
ANCHOR_MAX_RAD = 0.35  # rad
# From this contact force on, `contact` starts a chunk from the measured pose: in contact the
# labels' reference is the measured TCP pose and d is what presses (the labels' f_min, App. B).
ANCHOR_CONTACT_N = limits.LABEL_RULE_P[2]  # N
ANCHOR_MODES = ("measured", "carried", "contact")


class ReferenceAnchor:
    """Where a learned policy's twists are integrated from, by `mode`: `measured`, the measured
    TCP pose (the paper, App. A: "integrated from the current TCP pose"; the default); `carried`,
    the reference its previous chunk commands at the new observation's stamp; `contact`, carried
    in free space and measured in contact.

    Why carry: the controller pulls the TCP to the virtual target X_ref Exp(d) (paper, Sec. 4), so
    in free space the measured pose settles a displacement d away from the reference. A chunk
    integrated from the measured pose starts the reference there, and the next chunk's d moves
    it again: an unopposed d turns into a drift of up to |d| a chunk (a learned policy's small
    free-space d of a few mm climbed 0.5-2.2 cm/s; docs/performance.md). Carrying the reference
    on keeps d a displacement from the reference, as the labels define it; but a reference
    carried on into a rigid surface presses on top of d (measured in docs/performance.md).
    `contact` starts from the measured pose from ANCHOR_CONTACT_N on, where the labels' reference is
    the measured pose. Carried modes start from the measured pose too when there is no previous
    chunk of this episode covering the stamp, or when the carried reference lies more than
    ANCHOR_MAX_M / ANCHOR_MAX_RAD from the measured pose.
    """

    def __init__(self, mode: str = "measured") -> None:
        if mode not in ANCHOR_MODES:
            raise ValueError(f"unknown anchor {mode!r}; valid anchors: {', '.join(ANCHOR_MODES)}")
        self.mode = mode
        self._prev: tuple[int, np.ndarray, np.ndarray, float] | None = None  # stamp, start, twists, dt

    def reset(self) -> None:
        self._prev = None

    def start(self, stamp_ns: int, measured: np.ndarray, force_n: float = 0.0) -> np.ndarray:
        """The start pose (4, 4) for a chunk planned at `stamp_ns` with the TCP at `measured`,
        feeling a contact force of `force_n` N."""
        if self.mode == "measured" or self._prev is None or (self.mode == "contact" and force_n >= ANCHOR_CONTACT_N):
            return measured
        stamp0, start, twists, dt = self._prev
        tau = (stamp_ns - stamp0) * 1e-9
        if not 0.0 <= tau <= len(twists) * dt:
            return measured
        k = min(int(tau / dt), len(twists) - 1)
        knot = se3.integrate_body_twists(start, twists[:k], dt)[-1] if k else start
        carried = knot @ se3.exp_se3(twists[k] * (tau - k * dt))
        err = se3.inverse(measured) @ carried
        if np.linalg.norm(err[:3, 3]) > ANCHOR_MAX_M or np.linalg.norm(se3.log_so3(err[:3, :3])) > ANCHOR_MAX_RAD:
            return measured
        return carried

    def planned(self, stamp_ns: int, plan: PlannedChunk) -> None:
        """Remember the chunk planned at `stamp_ns`: the next one starts on its reference."""
        if self.mode == "measured":  # never read back
            return
        self._prev = (stamp_ns, np.array(plan.start), np.array(plan.twists), float(plan.dt))


# --- what a backend sees and offers ---------------------------------------------------------


@dataclass(slots=True)
class Observation:
    state: RobotState
    images: dict[str, np.ndarray]  # camera name -> (H, W, 3) uint8
    instruction: str
    task: str
    age_s: float  # of the RobotState, at the snapshot
    scene: SceneObjects | None = None  # newest …/scene/objects, for a backend that needs_scene


class SceneChoice(Protocol):
    """What `select` picks for an evaluation episode (a replay's demonstration)."""

    index: int  # which one (a dataset's episode_index)
    seed: int | None  # the scene seed to reset the sim to; None: the episode's own


@runtime_checkable
class PolicyBackend(Protocol):
    """A policy as the episode runtimes call it. `BackendBase` gives the optional parts' defaults."""

    name: str
    device: str
    cameras: tuple[str, ...]  # camera names the policy needs (…/camera/<name>)
    camera_size: tuple[int, int] | None  # (width, height) its images were trained at; None: any
    needs_instruction: bool
    predicts_compliance: bool  # False: the chunks carry stiff position gains (pi0), nothing to ablate

    def check_task(self, task: str) -> str | None:
        """A reason when the task is not supported, else None."""
        ...

    def needs_scene(self, task: str) -> bool:
        """Whether planning `task` takes the SceneObjects (…/scene/objects, Observation.scene)."""
        ...

    def select(self, episode: int, task: str) -> SceneChoice | None:
        """What the `episode`-th evaluation episode of `task` runs (its scene seed), for
        `start_episode(..., selected=)`; None: nothing to choose."""
        ...

    def start_episode(
        self, task: str, instruction: str, selected: SceneChoice | None = None, seed: int | None = None
    ) -> None:
        """A new episode of `task`. `seed`: the episode's scene seed where an evaluation knows it; a
        backend that samples (a learned model's flow noise) draws from it, so the episode plans the
        same chunks in every run, whatever ran before it in the process."""
        ...

    def warmup(self) -> None: ...

    def policy_name(self) -> str:
        """MotionChunk.policy of the current episode's chunks."""
        ...

    def infer(self, obs: Observation) -> PlannedChunk: ...

    def exhausted(self, stamp_ns: int) -> bool:
        """True once nothing more will happen in this episode (a replay that is over)."""
        ...


class BackendBase(ABC):
    """The optional parts of `PolicyBackend` with their defaults; a backend overrides what it has."""

    name: str = ""
    device: str = "cpu"
    cameras: tuple[str, ...] = ()
    camera_size: tuple[int, int] | None = None
    needs_instruction: bool = False
    predicts_compliance: bool = True

    def check_task(self, task: str) -> str | None:
        return None

    def needs_scene(self, task: str) -> bool:
        return False

    def select(self, episode: int, task: str) -> SceneChoice | None:
        return None

    def start_episode(
        self, task: str, instruction: str, selected: SceneChoice | None = None, seed: int | None = None
    ) -> None:
        return None

    def warmup(self) -> None:
        return None

    def policy_name(self) -> str:
        return self.name

    @abstractmethod
    def infer(self, obs: Observation) -> PlannedChunk:
        """The chunk planned from `obs`: the one part every backend writes itself."""

    def exhausted(self, stamp_ns: int) -> bool:
        return False


# --- the start handshake --------------------------------------------------------------------


def acknowledgement_stamp(st: TaskStatus) -> int:
    """From when states belong to the episode `st` acknowledges: a sim resets its scene and stamps
    on the RobotState's clock; any other acknowledger (an FR3's controller, wall clock) resets
    nothing: 0, any state."""
    return st.stamp_ns if st.source == "sim" else 0


class Acknowledgements:
    """Task id -> `acknowledgement_stamp` of the first `running` status seen for it, the newest
    `keep`. Fed every TaskStatus: an acknowledgement may overtake its start (another key)."""

    def __init__(self, keep: int = 16) -> None:
        self.keep = keep
        self._since: OrderedDict[str, int] = OrderedDict()

    def note(self, st: TaskStatus) -> None:
        if st.task_id and st.state == "running" and st.task_id not in self._since:
            self._since[st.task_id] = acknowledgement_stamp(st)
            while len(self._since) > self.keep:
                self._since.popitem(last=False)

    def since(self, task_id: str) -> int | None:
        return self._since.get(task_id)

    def forget(self, task_id: str) -> None:
        """Before a start that reuses a task id: only a new acknowledgement counts."""
        self._since.pop(task_id, None)

    def __contains__(self, task_id: str) -> bool:
        return task_id in self._since


@dataclass(slots=True)
class EpisodeStart:
    """The handshake of one episode: `since_ns` is None until the scene acknowledged `task_id`,
    then the stamp from which states and scene objects are the episode's (0: any)."""

    task_id: str
    since_ns: int | None = None

    @classmethod
    def begin(cls, task_id: str, acks: Acknowledgements) -> EpisodeStart:
        """A start without a task id runs at once; one with a task id once `acks` has it (maybe already)."""
        return cls(task_id, acks.since(task_id) if task_id else 0)

    @property
    def acknowledged(self) -> bool:
        return self.since_ns is not None

    def acknowledge(self, acks: Acknowledgements) -> bool:
        """True when this call found the acknowledgement in `acks` (the episode starts now)."""
        if self.since_ns is not None or self.task_id not in acks:
            return False
        self.since_ns = acks.since(self.task_id)
        return True

    def refusal(self, st: TaskStatus | None) -> str | None:
        """`st`'s reason when it says the scene refused this episode's start, else None."""
        if st is not None and st.task_id == self.task_id and st.state == "failed":
            return st.reason
        return None

    def fresh(self, msg: RobotState | SceneObjects | None) -> bool:
        """Whether `msg` is of this episode: acknowledged, and stamped at or after the acknowledgement."""
        return msg is not None and self.since_ns is not None and msg.stamp_ns >= self.since_ns

    def ready(self, state: RobotState | None, scene: SceneObjects | None, needs_scene: bool = True) -> bool:
        """A fresh state (and, when needed, fresh scene objects) to start from."""
        return self.fresh(state) and (not needs_scene or self.fresh(scene))
