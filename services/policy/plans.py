"""The scripted policies' plans: one per task (`SCRIPTS`), started at the first observation of
an episode and asked for a chunk at every observation after it (`services/policy/scripted.py`
serves them as `compvla-policy serve --policy scripted`). A plan sees what a policy sees: the RobotState (TCP pose
and the contact wrench) and, for the tasks with objects to find, the SceneObjects of
`…/scene/objects` (`Observation.scene`: poses and sizes as a camera sees them), never the sim's
hidden state (springs, masses, the task's internals). numpy and `shared` only: no torch.

Each plan composes the motion primitives of `shared.motion` (the scripted operators of
services/recorder/operators.py compose the same ones): a waypoint approach, a guarded descent
felt for the touch, a press regulated along one axis, a wipe along the seen surface, a release.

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

from shared import chunks, motion, se3
from shared.episode import PlannedChunk
from shared.fr3 import ERASER_FACE_BELOW_TCP_M, FINGER_FACE_M, GRIPPER_MAX_M
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON

DT_NS = int(CHUNK_DT_S * 1e9)


def _k(rot: float, along: float, across: float) -> np.ndarray:
    """The diagonal stiffness (k_R, k_p) in the compliance frames (shared.compliance): `rot` about
    every axis; `along` the displacement d (the contact axis), `across` it."""
    return np.array([rot, rot, rot, along, across, across])


def _along_z(push: float) -> np.ndarray:
    """The displacement 6-vector pushing `push` m along the TCP z axis (into the contact)."""
    return np.array([0.0, 0.0, 0.0, 0.0, 0.0, push])


class Plan(ABC):
    """A closed-loop plan: `observe` each observation, then `sample` the reference at future times.

    `sample(t)` (t in s since the plan started) gives the TCP pose (4x4), the gripper width, the
    stiffness k (6) and the displacement d (6) the plan wants at t, given what it observed last.
    Each task's plan composes the motion primitives of `shared.motion`.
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

    def chunk(self, obs) -> PlannedChunk:
        """The chunk at this observation: the knots sampled every dt from it (the runtime builds the MotionChunk)."""
        obs_ns = obs.state.stamp_ns
        self.observe(obs, (obs_ns - self.t0_ns) / 1e9)
        samples = [self.sample((obs_ns + i * DT_NS - self.t0_ns) / 1e9) for i in range(CHUNK_HORIZON + 1)]
        knots = [s[0] for s in samples]
        return PlannedChunk(
            start=knots[0],
            twists=chunks.twists_through(knots, CHUNK_DT_S),
            dt=CHUNK_DT_S,
            gripper=np.array([s[1] for s in samples[1:]], dtype=float),
            stiffness=np.array([s[2] for s in samples[1:]], dtype=float),
            displacement=np.array([s[3] for s in samples[1:]], dtype=float),
        )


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

    FACE = ERASER_FACE_BELOW_TCP_M  # the tool the arm holds
    ALIGN_S = 0.8  # s: turned flat to the seen board
    DESCENT_S = 2.0  # s: the reference down onto the seen surface
    PRESS_S = 0.6  # s: then d ramps in to D0...
    SWEEP_M, SWEEP_S = 0.24, 7.0  # ...and the wipe along the board's x, over the letters
    K = _k(30.0, 200.0, 500.0)  # soft along d (the contact axis, TCP z)
    FORCE = 10.0  # N: the press the plan regulates to
    D0 = FORCE / 200.0  # m: the press of the seen surface, before any feel
    GAIN = 0.002  # m of d per N of force error per s
    D_MAX = motion.displacement_bound(200.0)  # m: k d at most 85% of the safety layer's force bound
    GRIPPER = 0.04

    def __init__(self, obs) -> None:
        super().__init__(obs)
        # The TCP's height with the eraser's face on the seen board, and the board's rotation.
        self.board = motion.Plane.top_of(obs.scene, "board", obs.task, offset=self.FACE)
        self.flat = self.board.R @ self.T0[:3, :3]
        self.pressing = self.DESCENT_S + self.PRESS_S  # s: from here d is regulated on the feel
        self.wipe = motion.Wipe(
            self.board, self.T0[:2, 3], self.SWEEP_M, self.SWEEP_S, start=self.DESCENT_S, settle_s=self.PRESS_S
        )
        self.press = motion.Press(self.FORCE, gain=self.GAIN, hi=self.D_MAX, push=self.D0)
        self.clock = motion.Clock()

    def observe(self, obs, t: float) -> None:
        dt = self.clock.step(t)
        if t > self.pressing:
            self.press.update(float(obs.state.wrench_tcp[5]), t, dt)

    def sample(self, t: float):
        R = motion.turn(self.T0[:3, :3], self.flat, motion.ramp(t, self.ALIGN_S))  # turn flat
        x, y = self.wipe.xy(t)  # the wipe, once pressing
        z0 = float(self.T0[2, 3])
        z = z0 + (self.board.z(x, y) - z0) * motion.ramp(t, self.DESCENT_S)  # down onto the seen surface
        # Zero while the eraser comes down onto the board (touch without impact), then pressing.
        d = self.press.push if t > self.pressing else self.D0 * motion.ramp(t, self.PRESS_S, self.DESCENT_S)
        return motion.pose(R, [x, y, z]), self.GRIPPER, self.K, _along_z(d)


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
    K = _k(40.0, 400.0, 1000.0)  # soft along d (the press axis, TCP z)
    D_MIN = 0.002  # m: a little displacement from the start: the compliance frame stays on the press axis
    D_MAX = motion.displacement_bound(400.0)  # m: k d at most 85% of the safety layer's force bound
    GAIN = 4.0  # 1/s: d grows by this times the depth error per second
    FORCE_LIMIT = 24.0  # N: d does not grow above this felt force (the task fails at 30 N)

    def __init__(self, obs) -> None:
        super().__init__(obs)
        button, size = motion.scene_object(obs.scene, "dispenser_button", obs.task)
        self.xy = button[:2, 3].copy()
        self.touch_expected = float(button[2, 3] + size[2]) + self.FINGERTIP  # TCP height at the touch
        slow_z, floor_z = self.touch_expected + self.SLOW_ABOVE, self.touch_expected - 0.01  # no deeper untouched
        self.descent = motion.Descent(float(self.T0[2, 3]), slow_z, floor_z, self.FAST, self.SLOW)
        self.touch = motion.Touch(self.TOUCH_N, states=1)
        self.press = motion.Press(
            self.DEPTH, gain=self.GAIN, lo=self.D_MIN, hi=self.D_MAX, ramp_s=self.RAMP_S, force_limit=self.FORCE_LIMIT
        )
        self.touch_z: float | None = None  # the TCP height at the touch
        self.clock = motion.Clock()

    def observe(self, obs, t: float) -> None:
        dt = self.clock.step(t)
        z, felt = float(obs.state.tcp_pose[2]), float(obs.state.wrench_tcp[5])
        if self.touch_z is None:
            if t >= self.ALIGN_S and (self.touch.update(obs.state, felt) or self.descent.reached(z)):
                self.touch_z = z if self.touch.count else self.touch_expected
                self.press.start = t
            return
        self.press.update(self.touch_z - z, t, dt, felt)  # on the depth (touch height - TCP height)

    def sample(self, t: float):
        xy = motion.blend(self.T0[:2, 3], self.xy, motion.ramp(t, self.ALIGN_S))  # over the button
        if self.touch_z is None:
            z = self.descent.at(t - self.ALIGN_S)  # down until the touch is felt
        else:
            z = self.touch_z - self.press.goal_at(t)  # then to the goal depth below it
        return motion.pose(self.T0[:3, :3], [xy[0], xy[1], z]), 0.0, self.K, _along_z(self.press.push)


# --- pivot --------------------------------------------------------------------------------------


class PivotPlan(Plan):
    """Pivot: push the box's far end face toward the fixture, following the face as it turns.

    The face is found on the scene at every observation: the box pose gives its tilt and the
    bottom edge at the fixture that it turns about. The reference is the TCP with its closed
    fingers just on the far face turned to the reference tilt about that edge; d pushes into
    the face along its normal.
    """

    HEIGHT = 0.035  # m above the box's bottom face: a lever about the bottom edge at the lip
    FINGER = FINGER_FACE_M
    APPROACH = (0.6, 1.0)  # s: over the start, then down beside the face
    PUSH_IN_S = 0.6  # s: to the face, with the displacement ramping in
    K_FREE = _k(40.0, 600.0, 600.0)  # in the approach, no displacement
    K_PUSH = _k(40.0, 300.0, 600.0)  # soft along d (the face normal)
    PUSH_D = 0.02  # m along the face normal: at most 6 N
    RATE = math.radians(12.0)  # rad/s: the reference tilt advances at most this fast...
    LEAD = math.radians(6.0)  # ...and at most this far ahead of the observed tilt
    TILT_MAX = math.radians(100.0)  # the box stands on its end against the fixture there

    def __init__(self, obs) -> None:
        super().__init__(obs)
        box, self.half = motion.scene_object(obs.scene, "pivot_box", obs.task)
        self._see(box)
        self.tilt_ref = max(0.0, self.tilt_obs)
        self.clock = motion.Clock()
        start = self._tcp(self.tilt_ref, 0.01)
        over_z = max(float(self.T0[2, 3]), start[2, 3])
        self.approach = motion.Waypoints(self.T0).approach(start, over_z=over_z, seconds=self.APPROACH)
        self.t_push = self.approach.end

    def _see(self, box: np.ndarray) -> None:
        """The face as the box now lies: its tilt (its long axis turned up out of the table plane,
        the +x end up) and its bottom edge at the fixture (its -x end), which it turns about."""
        edge = box[:3, :3] @ np.array([-self.half[0], 0.0, -self.half[2]]) + box[:3, 3]
        self.face = motion.HingedFace(edge[0], edge[2], float(box[1, 3]), 2.0 * self.half[0], self.HEIGHT)
        self.tilt_obs = math.atan2(float(box[2, 0]), float(box[0, 0]))

    def _tcp(self, tilt: float, clearance: float) -> np.ndarray:
        """The TCP with the fingers `clearance` off the far face turned by `tilt` about the edge."""
        return self.face.tcp(self.T0[:3, :3], tilt, self.FINGER + clearance)

    def _tilt_ahead(self, dt: float) -> float:
        """The reference tilt dt on: at most RATE faster, LEAD ahead of the observed tilt (a box
        that does not turn stops the reference), TILT_MAX; never back."""
        return max(self.tilt_ref, min(self.tilt_ref + self.RATE * dt, self.tilt_obs + self.LEAD, self.TILT_MAX))

    def observe(self, obs, t: float) -> None:
        dt = self.clock.step(t)
        self._see(motion.scene_object(obs.scene, "pivot_box", obs.task)[0])
        if t > self.t_push:
            self.tilt_ref = self._tilt_ahead(dt)

    def sample(self, t: float):
        if t <= self.t_push:
            return self.approach.at(t)[0], 0.0, self.K_FREE, np.zeros(6)
        s = motion.ramp(t, self.PUSH_IN_S, self.t_push)  # in to the face, the push ramping in
        tilt = self._tilt_ahead(max(0.0, t - self.clock.t))  # ahead in this chunk, as the rate allows
        T = self._tcp(tilt, 0.01 * (1.0 - s))
        d = np.zeros(6)
        d[3:] = T[:3, :3].T @ -self.face.normal(tilt) * (self.PUSH_D * s)  # into the face, TCP frame
        return T, 0.0, self.K_PUSH, d


# --- pick_place ---------------------------------------------------------------------------------


class PickPlacePlan(Plan):
    """Pick and place: waypoints from the scene, with the gripper closing on the cube and opening
    over the target. Stiff-ish and without displacement: a position task, not a contact one."""

    HOVER = 0.1  # m above the table
    K = _k(60.0, 1000.0, 1000.0)
    OPEN, CLOSED = GRIPPER_MAX_M, 0.0
    LIFTED = 0.015  # m: the cube's bottom this far above the table when it came up with the hand

    def __init__(self, obs) -> None:
        super().__init__(obs)
        cube, half = motion.scene_object(obs.scene, "cube", obs.task)
        target, _ = motion.scene_object(obs.scene, "target", obs.task)
        self.half = float(half[2])
        self.table = float(cube[2, 3]) - self.half
        self.goal = target[:2, 3].copy()
        self.attempts = 0
        self._plan_from(self.T0, self.OPEN, cube, 0.0)

    def _plan_from(self, T: np.ndarray, gripper: float, cube: np.ndarray, t: float) -> None:
        """The strategy from pose T and gripper width at t: (let go,) approach the cube with the
        fingers turned to its faces, grasp, lift, carry over the target, set it down, release."""
        R = motion.facing(cube, self.T0[:3, :3])
        hover = self.table + self.HOVER

        def at(xy, z) -> np.ndarray:
            return motion.pose(R, [xy[0], xy[1], self.table + z])

        self.path = motion.Waypoints(T, gripper, start=t)
        if gripper < self.OPEN - 1e-3:  # a retry: let go first
            self.path.grip(0.6, self.OPEN, phase="release")
        (
            self.path.approach(at(cube[:2, 3], self.half), over_z=hover, seconds=(1.2, 1.0))
            .grip(0.8, self.CLOSED)
            .retreat(hover, 1.0, phase="lift")
            # Set down slowly: not dropped, not pressed.
            .approach(at(self.goal, self.half + 0.008), over_z=hover, seconds=(1.5, 1.2), phases=("carry", "place"))
            .release(0.6, self.OPEN, up_z=hover, up_s=0.8)
        )

    def observe(self, obs, t: float) -> None:
        cube, _ = motion.scene_object(obs.scene, "cube", obs.task)
        seg = self.path.segment(t)
        if seg is None or seg.phase != "carry":  # over the table at hover height: the cube should be up here
            return
        if float(cube[2, 3]) - self.half < self.table + self.LIFTED and self.attempts < 3:
            # The cube did not come up with the hand: open and approach it again where it lies now.
            self.attempts += 1
            T, g = self.path.hold(t)
            self._plan_from(T, g, cube, t)

    def sample(self, t: float):
        T, g = self.path.hold(t)
        return T, g, self.K, np.zeros(6)


SCRIPTS = {"erase": WipePlan, "cup_dispense": PressPlan, "pivot": PivotPlan, "pick_place": PickPlacePlan}
