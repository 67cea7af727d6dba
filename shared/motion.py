"""Motion primitives: the pieces every scripted task strategy is made of, written once.

The scripted policies' plans (services/policy/plans.py: chunks with compliance k and d) and the
scripted teleoperators (services/recorder/operators.py: leader TCP targets for a follower) do
the same few things on the same tasks, so they compose the same primitives, and each task's
strategy reads as a short list of them:

- frames: `rot_x` / `rot_y` / `rot_z`, `pose` (a 4x4 from R and p), `with_rotation`, `turn`
  (a rotation part of the way to another), `scene_object` (a seen object's pose and half
  sizes, or a clear error), `facing` (turned to an object's faces), `Plane` (a seen surface's
  height under a point), `HingedFace` (a face turning about an edge);
- timing: `ramp` (a smoothstep in time), `blend`, `Clock` (the step between calls),
  `move_seconds` (how long a smooth move must take at a peak speed);
- `Waypoints`: timed pose and gripper segments, each a smooth geodesic move from the last,
  with the task-level steps `approach` (over a target, then down onto it), `grip`, `retreat`
  and `release`;
- contact: `Touch` (a felt force that lasts), `Descent` (down fast, then slowly where the
  surface is expected, not past a floor), `Press` (a goal ramped in along one axis and the push
  that makes it integrated on the error, bounded; `displacement_bound` keeps a spring's push
  inside the safety layer's force bound), `Wipe` (a stroke along a seen surface).

Units SI, poses 4x4 in the base frame (docs/architecture.md, Conventions). numpy and shared
only: no torch. The SE(3) maps are `shared.se3`'s; nothing here is new SE(3) math.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from shared import limits, se3
from shared.chunks import smoothstep
from shared.messages import RobotState, SceneObjects

# --- frames -------------------------------------------------------------------------------------


def rot_x(a: float) -> np.ndarray:
    """The rotation by a (rad) about the x axis."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """The rotation by a (rad) about the y axis."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """The rotation by a (rad) about the z axis (a yaw, in the base frame: about the vertical)."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose(R: np.ndarray, p) -> np.ndarray:
    """The 4x4 transform with rotation R and position p."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def with_rotation(T: np.ndarray, R: np.ndarray) -> np.ndarray:
    """T turned to R where it stands (a copy)."""
    out = np.array(T, dtype=float)
    out[:3, :3] = R
    return out


def with_z(T: np.ndarray, z: float) -> np.ndarray:
    """T moved to height z, same rotation and x, y (a copy): over or under where it was."""
    out = np.array(T, dtype=float)
    out[2, 3] = z
    return out


def turn(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    """R0 turned the fraction s in [0, 1] of the way to R1, along the geodesic: a turn in place
    (the rotation part of `se3.interpolate_pose`, whose screw path would also move the TCP)."""
    R0 = np.asarray(R0, dtype=float)
    return R0 @ se3.exp_so3(float(s) * se3.log_so3(R0.T @ R1))


def scene_object(
    scene: SceneObjects | None, name: str, task: str, who: str = "the scripted policy"
) -> tuple[np.ndarray, np.ndarray]:
    """A seen object's 4x4 pose and half sizes (…/scene/objects: as a camera sees them, a few mm
    off), or a ValueError that says which task needed what and what the scene has instead."""
    if scene is None:
        raise ValueError(f"{task}: {who} needs the scene objects (…/scene/objects)")
    if name not in scene.names:
        raise ValueError(f"{task}: {who} sees no {name!r} in the scene objects (objects: {', '.join(scene.names)})")
    return scene.pose(name), np.asarray(scene.sizes[scene.names.index(name)], dtype=float)


def facing(T_obj: np.ndarray, R: np.ndarray, symmetry: float = math.pi / 2) -> np.ndarray:
    """R turned about the vertical to an object's faces: by the object's yaw, folded into
    [-symmetry / 2, symmetry / 2) (a cube is the same every 90 degrees), so the hand turns the least."""
    yaw = math.atan2(float(T_obj[1, 0]), float(T_obj[0, 0]))
    yaw = (yaw + symmetry / 2) % symmetry - symmetry / 2
    return rot_z(yaw) @ R


class Plane:
    """A flat surface as it is seen: its rotation R (the surface's normal is R's z axis), a point
    on it, and `offset`, a height kept above it (a tool's face below the TCP). `z(x, y)` is the
    height of the surface (plus offset) under (x, y): a path that follows it follows the slope."""

    def __init__(self, R: np.ndarray, point: np.ndarray, offset: float = 0.0) -> None:
        self.R = np.array(R, dtype=float)
        self.normal = self.R[:, 2]
        self.point = np.array(point, dtype=float)
        self.offset = float(offset)

    @classmethod
    def top_of(
        cls, scene: SceneObjects | None, name: str, task: str, who: str = "the scripted policy", offset: float = 0.0
    ) -> Plane:
        """The top face of a seen box (a board on the table)."""
        T, half = scene_object(scene, name, task, who)
        return cls(T[:3, :3], T[:3, 3] + T[:3, 2] * float(half[2]), offset)

    def z(self, x: float, y: float) -> float:
        n, t = self.normal, self.point
        return float(t[2] - (n[0] * (x - t[0]) + n[1] * (y - t[1])) / n[2]) + self.offset


class HingedFace:
    """A face that turns about an edge, as a box's end face does when the box pivots about its
    bottom edge: the face's point `height` above the edge on a box of `length` (the lever), and
    its outward normal, for the face turned by `tilt` up out of the table plane (rad). The turn
    is in the x-z plane at y; `tcp` is a pose `off` m out from that point along the normal."""

    def __init__(self, edge_x: float, edge_z: float, y: float, length: float, height: float) -> None:
        self.edge_x, self.edge_z, self.y = float(edge_x), float(edge_z), float(y)
        self.r = math.hypot(length, height)
        self.phi0 = math.atan2(height, length)

    def normal(self, tilt: float) -> np.ndarray:
        return np.array([math.cos(tilt), 0.0, math.sin(tilt)])

    def point(self, tilt: float) -> np.ndarray:
        a = self.phi0 + tilt
        return np.array([self.edge_x + self.r * math.cos(a), self.y, self.edge_z + self.r * math.sin(a)])

    def tcp(self, R: np.ndarray, tilt: float, off: float) -> np.ndarray:
        """The pose with rotation R at `off` m out from the face's point (negative: into the face)."""
        return pose(R, self.point(tilt) + self.normal(tilt) * off)


# --- timing -------------------------------------------------------------------------------------


def ramp(t: float, seconds: float, start: float = 0.0) -> float:
    """0 before `start`, 1 from `start + seconds`, smoothstep between: how far a move, a turn or
    a press has come in at t, starting and ending with zero rate."""
    return smoothstep((t - start) / seconds)


def blend(a, b, s: float):
    """(1 - s) a + s b: the point the fraction s of the way from a to b."""
    return (1 - s) * a + s * b


class Clock:
    """The time step between one call and the next, for what integrates as time goes (a press, a
    descent): never negative and at most `max_step`, so that a caller that stalled resumes where
    it was, without a leap. `t` is the time of the last call."""

    def __init__(self, max_step: float = math.inf, t: float = 0.0) -> None:
        self.max_step, self.t = max_step, t

    def step(self, t: float) -> float:
        dt, self.t = min(max(0.0, t - self.t), self.max_step), t
        return dt


def move_seconds(a, b, seconds: float, peak_speed: float) -> float:
    """How long a smooth move from a to b takes: `seconds`, or longer where it would peak above
    `peak_speed` (a smoothstep move peaks at 1.5 times its mean speed)."""
    return max(seconds, 1.5 * float(np.linalg.norm(np.asarray(b) - np.asarray(a))) / peak_speed)


class Segment(NamedTuple):
    """One timed move: from pose A at `start` to pose B at `end` (s), the gripper going to `gripper`."""

    start: float
    end: float
    A: np.ndarray
    B: np.ndarray
    gripper: float
    phase: str


class Waypoints:
    """Timed waypoints: segments of (seconds, pose, gripper), each a smooth geodesic move from the
    last pose (`se3.interpolate_pose` on a smoothstep in time: it starts and stops at rest, so
    the joins are continuous in pose and velocity). The gripper of a segment is commanded for
    its whole duration. Built by chaining `add` and the task-level steps below, from pose T0
    and gripper width `gripper0` at time `start` (s)."""

    def __init__(self, T0: np.ndarray, gripper0: float = 0.0, start: float = 0.0) -> None:
        self.segments: list[Segment] = []
        self.start = float(start)
        self._end, self._T, self._g = self.start, np.array(T0, dtype=float), float(gripper0)

    def add(
        self, seconds: float, T: np.ndarray | None = None, gripper: float | None = None, phase: str = ""
    ) -> Waypoints:
        """A move to T (None: stay) over `seconds`, the gripper going to `gripper` (None: as it is)."""
        T = self._T if T is None else np.array(T, dtype=float)
        g = self._g if gripper is None else float(gripper)
        self.segments.append(Segment(self._end, self._end + seconds, self._T, T, g, phase))
        self._end, self._T, self._g = self._end + seconds, T, g
        return self

    def approach(
        self,
        target: np.ndarray,
        *,
        over_z: float,
        seconds: tuple[float, ...],
        via: np.ndarray | None = None,
        phases: tuple[str, ...] | None = None,
    ) -> Waypoints:
        """Approach: over the target at height `over_z` first, then straight down onto it (through
        `via` where given: the last centimetres slowly, or down beside a face and then in to it).
        Coming from above, the hand does not sweep through what stands around the target.
        `seconds` (and `phases`) one per move: over, (via,) target."""
        down = [target] if via is None else [via, target]
        moves = [with_z(down[0], over_z), *down]
        if len(seconds) != len(moves):
            raise ValueError(
                f"approach: {len(moves)} moves, {len(seconds)} durations (one per move: over, via, target)"
            )
        for s, T, phase in zip(seconds, moves, phases or ("approach",) * len(moves), strict=True):
            self.add(s, T, phase=phase)
        return self

    def grip(self, seconds: float, width: float, phase: str = "grasp") -> Waypoints:
        """Close (or open) the gripper to `width` where the hand is, taking `seconds`."""
        return self.add(seconds, gripper=width, phase=phase)

    def retreat(self, z: float, seconds: float, phase: str = "retreat") -> Waypoints:
        """Straight up (or down) to height z from where the hand is: lift off what it holds or left."""
        return self.add(seconds, with_z(self._T, z), phase=phase)

    def release(self, seconds: float, width: float, *, up_z: float, up_s: float) -> Waypoints:
        """Release: open to `width` where the hand is, then retreat up to `up_z`."""
        return self.grip(seconds, width, phase="release").retreat(up_z, up_s)

    @property
    def end(self) -> float:
        """The time the last segment ends (s)."""
        return self._end

    @property
    def last(self) -> tuple[np.ndarray, float]:
        """The pose and gripper the waypoints end at."""
        return self._T, self._g

    def segment(self, t: float) -> Segment | None:
        """The segment under way at t (the first one before the start), None after the end."""
        for seg in self.segments:
            if t <= seg.end:
                return seg
        return None

    def at(self, t: float) -> tuple[np.ndarray, float] | None:
        """The pose and gripper at t, None after the end (the strategy is done)."""
        seg = self.segment(t)
        if seg is None:
            return None
        return se3.interpolate_pose(seg.A, seg.B, smoothstep((t - seg.start) / (seg.end - seg.start))), seg.gripper

    def hold(self, t: float) -> tuple[np.ndarray, float]:
        """The pose and gripper at t, the last ones held after the end."""
        at = self.at(t)
        return self.last if at is None else at


# --- contact ------------------------------------------------------------------------------------


class Touch:
    """Feeling for a contact: a felt force above `newtons` over `states` consecutive RobotStates
    (a jolt is not a touch). States are counted once each, by their stamp, however often asked."""

    def __init__(self, newtons: float = 1.5, states: int = 3) -> None:
        self.newtons, self.states = newtons, states
        self._stamp, self.count = -1, 0

    def update(self, state: RobotState, felt: float) -> bool:
        """Count this state (a new one) with the felt force along the contact axis; whether touching."""
        if state.stamp_ns != self._stamp:
            self._stamp = state.stamp_ns
            self.count = self.count + 1 if felt > self.newtons else 0
        return self.count >= self.states

    def reset(self) -> None:
        self.count = 0


class Descent:
    """A guarded descent onto a surface that is expected but not known exactly: down at `fast`
    from z0 to `slow_z`, then at `slow` (touch, don't hit), and never below `floor_z`, where the
    surface should have been met (`reached`). A planner samples it ahead (`at`), an operator
    steps it as it goes (`step`); the touch itself is felt (`Touch`), not assumed."""

    def __init__(self, z0: float, slow_z: float, floor_z: float, fast: float, slow: float) -> None:
        self.z0, self.slow_z, self.floor_z, self.fast, self.slow = z0, slow_z, floor_z, fast, slow
        self.fast_s = max(0.0, (z0 - slow_z) / fast)

    def at(self, s: float) -> float:
        """The height s seconds into the descent."""
        s = max(0.0, s)
        z = self.z0 - self.fast * s if s <= self.fast_s else self.slow_z - self.slow * (s - self.fast_s)
        return max(z, self.floor_z)

    def step(self, z: float, dt: float) -> float:
        """The height dt after z."""
        return z - (self.slow if z < self.slow_z else self.fast) * dt

    def reached(self, z: float) -> bool:
        """Down to the floor: no surface was felt where it was expected."""
        return z < self.floor_z


def displacement_bound(k: float, share: float = 0.85) -> float:
    """The largest push d along an axis of stiffness k (N/m) a plan commands: its spring k d at
    most `share` of the safety layer's force bound, and d inside its displacement bound
    (`shared.limits`), so the safety layer never has to scale it."""
    return min(share * limits.FORCE_MAX / k, limits.D_POS_MAX)


class Press:
    """Pressing in along one axis: a goal (a force in N, or a depth in m) ramped in smoothly over
    `ramp_s` from `start` (0: there at once), and the push that makes it (a virtual displacement
    d, or how far a leader is led past the surface) integrated on the error to the goal at `gain`
    per s, inside [lo, hi]. What the contact takes (a spring, the surface's true height) is not
    known, so the push is found by feel, as an operator finds it. With `force_limit`, the push
    grows only while the felt force is below the limit (it may always ease off)."""

    def __init__(
        self,
        goal: float,
        gain: float,
        hi: float,
        *,
        lo: float = 0.0,
        push: float | None = None,
        ramp_s: float = 0.0,
        start: float = 0.0,
        force_limit: float = math.inf,
    ) -> None:
        if not lo <= hi:
            raise ValueError(f"Press: lo {lo} above hi {hi}")
        self.goal, self.gain, self.lo, self.hi = goal, gain, lo, hi
        self.push = lo if push is None else push
        self.ramp_s, self.start, self.force_limit = ramp_s, start, force_limit

    def goal_at(self, t: float) -> float:
        """The goal at t: rising smoothly (monotone) from 0 at `start` to `goal`."""
        return self.goal * ramp(t, self.ramp_s, self.start) if self.ramp_s > 0.0 else self.goal

    def update(self, measured: float, t: float, dt: float, felt: float = -math.inf) -> float:
        """Integrate the push on the error goal - measured over dt; the push."""
        err = self.goal_at(t) - measured
        if felt < self.force_limit or err < 0.0:
            self.push = float(np.clip(self.push + self.gain * err * dt, self.lo, self.hi))
        return self.push


class Wipe:
    """A wipe: a stroke along a seen surface, from xy0 `length` m along `direction` (a unit xy
    vector, base frame) in `seconds`, smoothstep in time. It starts `settle_s` after `start`
    (while the press comes in) and, for a hand, wobbles `wobble_m` across the stroke at
    `wobble_hz` from `start` (a hand does not wipe in a straight line). Its height at each point is
    the surface's (`Plane.z`): the stroke follows the seen slope."""

    def __init__(
        self,
        surface: Plane,
        xy0,
        length: float,
        seconds: float,
        *,
        start: float = 0.0,
        settle_s: float = 0.0,
        direction=(1.0, 0.0),
        wobble_m: float = 0.0,
        wobble_hz: float = 0.0,
    ) -> None:
        self.surface, self.xy0 = surface, np.array(xy0, dtype=float)
        self.length, self.seconds, self.start, self.settle_s = length, seconds, start, settle_s
        self.direction = np.asarray(direction, dtype=float)
        self.wobble_m, self.wobble_hz = wobble_m, wobble_hz

    def progress(self, t: float) -> float:
        """How far the stroke is at t, 0 to 1 (unclamped: below 0 before, above 1 after)."""
        return (t - self.start - self.settle_s) / self.seconds

    def done(self, t: float) -> bool:
        return self.progress(t) >= 1.0

    def xy(self, t: float) -> np.ndarray:
        """The stroke's point at t."""
        along = self.length * smoothstep(self.progress(t))
        across = self.wobble_m * np.sin(2 * np.pi * self.wobble_hz * max(0.0, t - self.start))
        dx, dy = self.direction
        return np.array([self.xy0[0] + dx * along - dy * across, self.xy0[1] + dy * along + dx * across])

    def z(self, t: float) -> float:
        """The surface's height under the stroke's point at t."""
        x, y = self.xy(t)
        return self.surface.z(x, y)
