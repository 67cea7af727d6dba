"""Scripted policies: a task's scripted operator as a no-model policy (`compvla-policy serve --policy scripted`).

One plan per task (`SCRIPTS`), started at the first observation of an episode and asked for a
chunk at every observation after it. A plan sees what a policy sees: the RobotState (TCP pose
and the contact wrench) and, for the tasks with objects to find, the SceneObjects of
`…/scene/objects` (`Observation.scene`: poses and sizes as a camera sees them), never the sim's
hidden state (springs, masses, the task's internals). numpy and `shared` only: no torch.

The plans use the paper's idea: directional compliance (soft along the contact axis, stiffer
across it) and force through the virtual displacement d (force about k d along the soft axis),
with k and d inside the limits every side shares (`shared.limits`: |k_p d_p| <= FORCE_MAX,
|d_p| <= D_POS_MAX):

- erase (`WipePlan`): turn the eraser flat to the board seen in the scene, lower it onto the
  seen surface and wipe along base +x following the seen slope, soft along the TCP z axis
  (k_p = 200 N/m) with d into the board integrated on the felt force towards 10 N (the board's
  height and tilt vary per episode and the scene estimate is a few mm off: the feel corrects
  it). Its reference is absolute (the plan's pose at the observation time, not the measured
  pose), so tracking lag under friction does not accumulate from chunk to chunk.
- cup_dispense (`PressPlan`): over the button seen in the scene, come down slowly until the
  felt force says "touch" (the touch height is the TCP height then), then press to 15 mm
  below it: the reference goes to that depth and the displacement d along the press axis
  (k = 400 N/m) is integrated on the observed depth error (depth = touch height - TCP height),
  so k d ends up being what the seed's spring needs, 12-23 N; d does not grow while the felt
  force is above 24 N (the task fails above 30 N).
- pivot (`PivotPlan`): push the box's far end face toward the fixture 3.5 cm above the table,
  soft along the face normal (k = 300 N/m) with d = 2 cm into the face (at most 6 N), the
  reference on the face as it turns: turned by an angle that advances at most 12 deg/s and
  at most 6 deg ahead of the box's observed tilt (the push makes the box lead the reference;
  a box that does not turn stops the reference), up to 100 deg, where the box stands on its
  end against the fixture.
- pick_place (`PickPlacePlan`): stiff-ish waypoints (k_p = 1000 N/m, d = 0): over the cube
  seen in the scene with the fingers turned to its faces, down, close, lift, carry over the
  target square, down, open, up. The grasp is checked on the scene: a cube that did not come
  up with the hand is approached again from where it now lies.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from shared import chunks, limits, se3
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON

DT_NS = int(CHUNK_DT_S * 1e9)


def _pose(R: np.ndarray, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _scene_object(obs, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The 4x4 pose and the half sizes of a scene object, or a clear error naming what is missing."""
    scene = getattr(obs, "scene", None)
    if scene is None:
        raise ValueError(f"{obs.task}: the scripted policy needs the scene objects (…/scene/objects)")
    if name not in scene.names:
        raise ValueError(f"{obs.task}: no {name!r} in the scene objects (objects: {', '.join(scene.names)})")
    return scene.pose(name), np.asarray(scene.sizes[scene.names.index(name)], dtype=float)


class Plan(ABC):
    """A closed-loop plan: `observe` each observation, then `sample` the reference at future times.

    `sample(t)` (t in s since the plan started) gives the TCP pose (4x4), the gripper width, the
    stiffness k (6) and the displacement d (6) the plan wants at t, given what it observed last.
    """

    needs_scene = True

    def __init__(self, obs) -> None:
        self.t0_ns = obs.state.stamp_ns
        self.T0 = se3.pose_to_matrix(obs.state.tcp_pose)

    @classmethod
    def start(cls, obs) -> Plan:
        return cls(obs)

    def observe(self, obs, t: float) -> None:
        return None

    @abstractmethod
    def sample(self, t: float) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
        """(pose, gripper, k, d) the plan wants at t; each task's plan defines it."""

    def chunk(self, obs) -> dict[str, np.ndarray]:
        """The chunk at this observation (the server builds the MotionChunk)."""
        obs_ns = obs.state.stamp_ns
        self.observe(obs, (obs_ns - self.t0_ns) / 1e9)
        samples = [self.sample((obs_ns + i * DT_NS - self.t0_ns) / 1e9) for i in range(CHUNK_HORIZON + 1)]
        knots = [s[0] for s in samples]
        return {
            "start": knots[0],
            "twists": chunks.twists_through(knots, CHUNK_DT_S),
            "gripper": np.array([s[1] for s in samples[1:]], dtype=float),
            "stiffness": np.array([s[2] for s in samples[1:]], dtype=float),
            "displacement": np.array([s[3] for s in samples[1:]], dtype=float),
            "dt": CHUNK_DT_S,
        }


# --- erase --------------------------------------------------------------------------------------


class WipePlan(Plan):
    """Erase: the eraser turned flat to the board it sees, lowered onto it, then pressed with a
    regulated force while wiping along the board's x over the letters.

    The board is seen through the scene estimate (…/scene/objects: a few mm and about a degree
    off) and its height and tilt vary per episode, so the plan never trusts a height: its
    reference goes down to the *seen* surface and follows its seen slope, and the force comes
    from the virtual displacement d along the soft TCP z axis (k_p = 200 N/m), integrated on
    the felt force along TCP z towards FORCE (10 N): the estimate's error becomes a few N of
    force error that the integrator removes, as an operator regulates on what they feel.
    """

    FACE = 0.01  # m: the eraser's wiping face below the TCP (the tool the arm holds)
    ALIGN_S = 0.8  # s: turned flat to the seen board
    DESCENT_S = 2.0  # s: the reference down onto the seen surface
    PRESS_S = 0.6  # s: then d ramps in to D0...
    SWEEP_M, SWEEP_S = 0.24, 7.0  # ...and the wipe along the board's x, over the letters
    K = np.array([30.0, 30.0, 30.0, 200.0, 500.0, 500.0])  # soft along d (the contact axis)
    FORCE = 10.0  # N: the press the plan regulates to
    D0 = FORCE / 200.0  # m: the press of the seen surface, before any feel
    GAIN = 0.002  # m of d per N of force error per s
    D_MAX = 0.85 * limits.FORCE_MAX / 200.0  # m: k d at most 85% of the safety layer's force bound
    GRIPPER = 0.04

    def __init__(self, obs) -> None:
        super().__init__(obs)
        from services.recorder.operators import Board  # the plane the operator sees, one definition

        self.board = Board(obs.scene)
        self.R = self.board.R @ self.T0[:3, :3]
        self.d = self.D0
        self._t_last = 0.0

    def _surface(self, x: float, y: float) -> float:
        return self.board.z(x, y) + self.FACE

    def observe(self, obs, t: float) -> None:
        dt, self._t_last = max(0.0, t - self._t_last), t
        if t > self.DESCENT_S + self.PRESS_S:
            felt = float(obs.state.wrench_tcp[5])
            self.d = float(np.clip(self.d + self.GAIN * (self.FORCE - felt) * dt, 0.0, self.D_MAX))

    def sample(self, t: float):
        T = self.T0.copy()
        T[:3, :3] = se3.interpolate_pose(self.T0, _pose(self.R, self.T0[:3, 3]), chunks.smoothstep(t / self.ALIGN_S))[
            :3, :3
        ]
        T[0, 3] += self.SWEEP_M * chunks.smoothstep((t - self.DESCENT_S - self.PRESS_S) / self.SWEEP_S)
        z0, surface = float(self.T0[2, 3]), self._surface(T[0, 3], T[1, 3])
        T[2, 3] = z0 + (surface - z0) * chunks.smoothstep(t / self.DESCENT_S)
        ramp = chunks.smoothstep((t - self.DESCENT_S) / self.PRESS_S)
        d = np.zeros(6)
        # Zero while the eraser comes down onto the board (touch without impact), then pressing.
        d[5] = self.d if t > self.DESCENT_S + self.PRESS_S else self.D0 * ramp
        return T, self.GRIPPER, self.K, d


# --- cup_dispense -------------------------------------------------------------------------------


class PressPlan(Plan):
    """Cup dispense: over the button, touch it, press it to the middle of the band, hold.

    The force the band takes depends on the dispenser's spring (unknown, it varies per seed);
    the depth does not. So the press is regulated on depth: the reference goes to the goal
    depth below the touch height and d, along the press axis (TCP z, down), is integrated on
    the depth error, i.e. k d converges to the force the spring needs.
    """

    ALIGN_S = 0.8  # s: over the button's centre first
    FAST, SLOW = 0.03, 0.006  # m/s: descent speeds, slow for the last SLOW_ABOVE before the touch
    SLOW_ABOVE = 0.015  # m
    FINGERTIP = 0.009  # m: the closed fingertips' lowest point below the TCP (hand geometry)
    TOUCH_N = 1.5  # felt force along TCP z that says "touching"
    DEPTH = 0.015  # m: the middle of the band
    RAMP_S = 1.5  # s: the goal depth ramps in over this
    K_PRESS, K_SIDE, K_ROT = 400.0, 1000.0, 40.0
    D_MIN = 0.002  # m: a little displacement from the start: the compliance frame stays on the press axis
    D_MAX = 0.85 * limits.FORCE_MAX / K_PRESS  # m: k d at most 85% of the safety layer's force bound
    GAIN = 4.0  # 1/s: d grows by this times the depth error per second
    FORCE_LIMIT = 24.0  # N: d does not grow above this felt force (the task fails at 30 N)

    def __init__(self, obs) -> None:
        super().__init__(obs)
        button, size = _scene_object(obs, "dispenser_button")
        self.xy = button[:2, 3].copy()
        self.touch_expected = float(button[2, 3] + size[2]) + self.FINGERTIP  # TCP height at the touch
        z0 = float(self.T0[2, 3])
        self.slow_z = self.touch_expected + self.SLOW_ABOVE
        self.fast_s = max(0.0, (z0 - self.slow_z) / self.FAST)
        self.floor_z = self.touch_expected - 0.01  # not deeper than this without a touch
        self.touch_z: float | None = None
        self.t_touch = 0.0
        self.d = self.D_MIN
        self._t_last = 0.0
        self.depth = 0.0

    def observe(self, obs, t: float) -> None:
        dt, self._t_last = max(0.0, t - self._t_last), t
        z, felt = float(obs.state.tcp_pose[2]), float(obs.state.wrench_tcp[5])
        if self.touch_z is None:
            if t >= self.ALIGN_S and (felt > self.TOUCH_N or z <= self.floor_z):
                self.touch_z, self.t_touch = (z if felt > self.TOUCH_N else self.touch_expected), t
            return
        self.depth = self.touch_z - z
        err = self._goal(t) - self.depth
        if felt < self.FORCE_LIMIT or err < 0.0:
            self.d = float(np.clip(self.d + self.GAIN * err * dt, self.D_MIN, self.D_MAX))

    def _goal(self, t: float) -> float:
        return self.DEPTH * chunks.smoothstep((t - self.t_touch) / self.RAMP_S)

    def _descent_z(self, t: float) -> float:
        s = max(0.0, t - self.ALIGN_S)
        z0 = float(self.T0[2, 3])
        if s <= self.fast_s:
            z = z0 - self.FAST * s
        else:
            z = self.slow_z - self.SLOW * (s - self.fast_s)
        return max(z, self.floor_z)

    def sample(self, t: float):
        T = self.T0.copy()
        a = chunks.smoothstep(t / self.ALIGN_S)
        T[:2, 3] = (1 - a) * self.T0[:2, 3] + a * self.xy
        T[2, 3] = self._descent_z(t) if self.touch_z is None else self.touch_z - self._goal(t)
        k = np.array([self.K_ROT] * 3 + [self.K_PRESS, self.K_SIDE, self.K_SIDE])
        d = np.array([0.0, 0.0, 0.0, 0.0, 0.0, self.d])
        return T, 0.0, k, d


# --- pivot --------------------------------------------------------------------------------------


class PivotPlan(Plan):
    """Pivot: push the box's far end face toward the fixture, following the face as it turns.

    The face is found on the scene at every observation: the box pose gives its tilt and the
    bottom edge at the fixture that it turns about. The reference is the TCP with its closed
    fingers just on the far face turned to the reference tilt about that edge; d pushes into
    the face along its normal.
    """

    HEIGHT = 0.035  # m above the box's bottom face: a lever about the bottom edge at the lip
    FINGER = 0.012  # m from the TCP to the closed fingers' pushing face
    APPROACH = (0.6, 1.0)  # s: over the start, then down beside the face
    PUSH_IN_S = 0.6  # s: to the face, with the displacement ramping in
    K_PUSH, K_SIDE, K_ROT = 300.0, 600.0, 40.0
    K_FREE = 600.0  # N/m in the approach, no displacement
    PUSH_D = 0.02  # m along the face normal: at most 6 N
    RATE = math.radians(12.0)  # rad/s: the reference tilt advances at most this fast...
    LEAD = math.radians(6.0)  # ...and at most this far ahead of the observed tilt
    TILT_MAX = math.radians(100.0)  # the box stands on its end against the fixture there

    def __init__(self, obs) -> None:
        super().__init__(obs)
        box, self.half = _scene_object(obs, "pivot_box")
        self.edge, self.y = self._edge(box), float(box[1, 3])
        self.L = 2.0 * self.half[0]
        self.r = math.hypot(self.L, self.HEIGHT)
        self.phi0 = math.atan2(self.HEIGHT, self.L)
        self.tilt_obs = self._tilt(box)
        self.tilt_ref = max(0.0, self.tilt_obs)
        self.t_push = sum(self.APPROACH)
        self._t_last = 0.0
        start = self._tcp(self.tilt_ref, 0.01)
        above = start.copy()
        above[2, 3] = max(float(self.T0[2, 3]), start[2, 3])
        self.waypoints = [(0.0, self.T0), (self.APPROACH[0], above), (self.t_push, start)]

    def _edge(self, box: np.ndarray) -> np.ndarray:
        """The edge the box turns about, as it now lies: its bottom edge at the fixture (its -x end)."""
        return box[:3, :3] @ np.array([-self.half[0], 0.0, -self.half[2]]) + box[:3, 3]

    @staticmethod
    def _tilt(box: np.ndarray) -> float:
        """How far the box's long axis has turned up out of the table plane, its +x end up (rad)."""
        return math.atan2(float(box[2, 0]), float(box[0, 0]))

    def _tcp(self, tilt: float, clearance: float) -> np.ndarray:
        """The TCP with the fingers `clearance` off the far face turned by `tilt` about the edge."""
        normal = np.array([math.cos(tilt), 0.0, math.sin(tilt)])
        a = self.phi0 + tilt
        contact = self.edge + np.array([self.r * math.cos(a), 0.0, self.r * math.sin(a)])
        contact[1] = self.y
        return _pose(self.T0[:3, :3], contact + normal * (self.FINGER + clearance))

    def observe(self, obs, t: float) -> None:
        dt, self._t_last = max(0.0, t - self._t_last), t
        box, _ = _scene_object(obs, "pivot_box")
        self.tilt_obs = self._tilt(box)
        self.edge, self.y = self._edge(box), float(box[1, 3])
        if t > self.t_push:
            step = min(self.tilt_ref + self.RATE * dt, self.tilt_obs + self.LEAD, self.TILT_MAX)
            self.tilt_ref = max(self.tilt_ref, step)

    def sample(self, t: float):
        k_free = np.array([self.K_ROT] * 3 + [self.K_FREE] * 3)
        if t <= self.t_push:
            (t_a, A), (t_b, B) = next(
                (w, v) for w, v in zip(self.waypoints, self.waypoints[1:], strict=False) if t <= v[0]
            )
            return se3.interpolate_pose(A, B, chunks.smoothstep((t - t_a) / (t_b - t_a))), 0.0, k_free, np.zeros(6)
        s = chunks.smoothstep((t - self.t_push) / self.PUSH_IN_S)
        # Ahead in this chunk, the tilt goes on as the rate allows, not past LEAD from the last observation.
        ahead = min(self.tilt_ref + self.RATE * max(0.0, t - self._t_last), self.tilt_obs + self.LEAD, self.TILT_MAX)
        tilt = max(self.tilt_ref, ahead)
        T = self._tcp(tilt, 0.01 * (1.0 - s))
        inward = -np.array([math.cos(tilt), 0.0, math.sin(tilt)])  # into the face, base frame
        d = np.zeros(6)
        d[3:] = T[:3, :3].T @ inward * (self.PUSH_D * s)
        k = np.array([self.K_ROT] * 3 + [self.K_PUSH, self.K_SIDE, self.K_SIDE])
        return T, 0.0, k, d


# --- pick_place ---------------------------------------------------------------------------------


class PickPlacePlan(Plan):
    """Pick and place: waypoints from the scene, with the gripper closing on the cube and opening
    over the target. Stiff-ish and without displacement: a position task, not a contact one."""

    HOVER = 0.1  # m above the table
    K_POS, K_ROT = 1000.0, 60.0
    OPEN, CLOSED = 0.08, 0.0
    LIFTED = 0.015  # m: the cube's bottom this far above the table when it came up with the hand

    def __init__(self, obs) -> None:
        super().__init__(obs)
        cube, half = _scene_object(obs, "cube")
        target, _ = _scene_object(obs, "target")
        self.half = float(half[2])
        self.table = float(cube[2, 3]) - self.half
        self.goal = target[:2, 3].copy()
        self.attempts = 0
        self._plan_from(self.T0, self.OPEN, cube, 0.0)

    def _grasp_rotation(self, cube: np.ndarray) -> np.ndarray:
        yaw = math.atan2(float(cube[1, 0]), float(cube[0, 0]))
        yaw = (yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4  # the cube is 90-degree symmetric
        return _rot_z(yaw) @ self.T0[:3, :3]

    def _plan_from(self, T: np.ndarray, gripper: float, cube: np.ndarray, t: float) -> None:
        R = self._grasp_rotation(cube)
        c, g = cube[:2, 3], self.goal
        hover, table, half = self.HOVER, self.table, self.half

        def at(xy, z) -> np.ndarray:
            return _pose(R, [xy[0], xy[1], table + z])

        self.segments: list[tuple[float, float, np.ndarray, np.ndarray, float, str]] = []
        self._end, self._T, self._g = t, T, gripper
        if gripper < self.OPEN - 1e-3:  # a retry: let go first
            self._add(0.6, gripper=self.OPEN, phase="release")
        self._add(1.2, at(c, hover), phase="approach")
        self._add(1.0, at(c, half), phase="approach")
        self._add(0.8, gripper=self.CLOSED, phase="grasp")
        self._add(1.0, at(c, hover), phase="lift")
        self._add(1.5, at(g, hover), phase="carry")
        self._add(1.2, at(g, half + 0.008), phase="place")  # slowly: set down, not dropped, not pressed
        self._add(0.6, gripper=self.OPEN, phase="release")
        self._add(0.8, at(g, hover), phase="retreat")

    def _add(self, seconds: float, T: np.ndarray | None = None, gripper: float | None = None, phase: str = "") -> None:
        T = self._T if T is None else T
        g = self._g if gripper is None else gripper
        self.segments.append((self._end, self._end + seconds, self._T, T, g, phase))
        self._end, self._T, self._g = self._end + seconds, T, g

    def _segment(self, t: float):
        for seg in self.segments:
            if t <= seg[1]:
                return seg
        return None

    def observe(self, obs, t: float) -> None:
        cube, _ = _scene_object(obs, "cube")
        seg = self._segment(t)
        if seg is None or seg[5] != "carry":  # over the table at hover height: the cube should be up here
            return
        if float(cube[2, 3]) - self.half < self.table + self.LIFTED and self.attempts < 3:
            # The cube did not come up with the hand: open and approach it again where it lies now.
            self.attempts += 1
            T, g = self._reference(t)
            self._plan_from(T, g, cube, t)

    def _reference(self, t: float) -> tuple[np.ndarray, float]:
        seg = self._segment(t)
        if seg is None:
            return self._T, self._g
        start, end, A, B, g, _ = seg
        return se3.interpolate_pose(A, B, chunks.smoothstep((t - start) / (end - start))), g

    def sample(self, t: float):
        T, g = self._reference(t)
        return T, g, np.array([self.K_ROT] * 3 + [self.K_POS] * 3), np.zeros(6)


SCRIPTS = {"erase": WipePlan, "cup_dispense": PressPlan, "pivot": PivotPlan, "pick_place": PickPlacePlan}


class ScriptedBackend:
    """The serve backend of `--policy scripted`: one plan per episode, started at its first observation."""

    name = "scripted"
    device = "cpu"
    cameras: tuple[str, ...] = ()  # works from the TCP pose and the scene objects

    needs_instruction = False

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

    def start_episode(self, task: str, instruction: str) -> None:
        self._task, self._plan = task, None

    def warmup(self) -> None:
        return None

    def policy_name(self) -> str:
        return f"scripted:{self._task}"

    def infer(self, obs) -> dict[str, np.ndarray]:
        if self._plan is None:
            if self.needs_scene(self._task) and getattr(obs, "scene", None) is None:
                raise ValueError(f"no scene objects yet: the scripted {self._task} policy plans from …/scene/objects")
            self._plan = SCRIPTS[self._task].start(obs)
        return self._plan.chunk(obs)
