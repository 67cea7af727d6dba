"""Scripted operators: what a human does through the teleop interface, as a program.

An operator sees what a human at the leader sees and feels: the follower's TCP pose and the
contact wrench on `…/robot/state` (the haptic feedback). It answers with leader targets
(`TeleopTarget`), which the controller in `--teleop` mode follows with slight compliance; it
never touches the simulation. Contact force is made the way an operator makes it: by moving
the leader past the surface until the felt force is right (the follower's compliance turns
that overshoot into force), with the overshoot regulated on the felt force.

Each operator is seeded: force, speed and path vary from demonstration to demonstration, so
a batch of demonstrations covers a range of the task rather than one trajectory.

Each operator composes the motion primitives of `shared.motion`, as the scripted policies'
plans (services/policy/plans.py) do: a waypoint approach, a guarded descent felt for the touch,
a press regulated along one axis, a wipe along the seen surface, a release.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shared import chunks, motion, se3
from shared.fr3 import ERASER_FACE_BELOW_TCP_M, FINGER_FACE_M, GRIPPER_MAX_M
from shared.messages import RobotState, SceneObjects

WHO = "the operator"  # who needs the scene, in the errors


class Operator(Protocol):
    """What the demo runner drives: a leader target per tick, the gripper width it holds, and
    the phase it is in (recorded with each target)."""

    phase: str
    gripper: float  # m

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        """The leader's TCP target (4, 4) at t s into the episode; None when the operator is done."""


class EraseOperator:
    """Erase: come down onto the board, press with a steady force, wipe along the letters, lift.

    The task starts the eraser above the nominal board before the first letter, the letters in
    a row along the board's x. The operator sees the board through the scene estimate (a few
    mm and a degree off, `services.sim.tasks.base.PERCEPTION_POS_M`): it turns the eraser flat
    to the board it sees, slows down before the surface it expects, and feels for the touch;
    from then on it follows the board's seen slope, corrected by where the touch really was,
    and regulates the press on the felt force.
    """

    task = "erase"
    CONTACT_N = 1.5  # felt force that says "touching"...
    CONTACT_STATES = 3  # ...over this many consecutive states (30 ms at 100 Hz)
    ALIGN_S = 0.8  # s: the eraser turned flat to the seen board first
    DESCENT_SPEED = 0.025  # m/s
    TOUCH_SPEED = 0.008  # m/s, the last centimetres: touch, don't hit
    SLOW_ABOVE = 0.02  # m above the expected surface: slow down
    REACH_BELOW = 0.03  # m below the expected surface: no board there
    FACE = ERASER_FACE_BELOW_TCP_M  # the tool the operator holds
    PRESS_S = 0.6  # s: the force ramps in over this, then the wipe
    FORCE_GAIN = 0.004  # m of overshoot per N of force error per second
    MAX_OVERSHOOT = 0.03  # m past the surface
    LIFT_M, LIFT_S = 0.05, 1.0  # up off the board at the end

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        self.T0 = np.array(T0, dtype=float)
        self.board = motion.Plane.top_of(scene, "board", self.task, WHO, offset=self.FACE)  # TCP height, face on it
        self.flat = self.board.R @ self.T0[:3, :3]  # tilted with the board it sees
        force = float(rng.uniform(11.0, 15.0))  # N: firm, inside the wiping band (4-30 N)
        sweep_m, sweep_s = float(0.24 + rng.uniform(0.0, 0.02)), float(rng.uniform(6.0, 8.0))
        wobble_m, wobble_hz = float(rng.uniform(0.0, 0.004)), float(rng.uniform(0.3, 0.8))  # not a straight line
        self.gripper = 0.04
        e = self.expected = self.board.z(*self.T0[:2, 3])  # the seen surface under the start
        self.descent = motion.Descent(
            self.T0[2, 3], e + self.SLOW_ABOVE, e - self.REACH_BELOW, self.DESCENT_SPEED, self.TOUCH_SPEED
        )
        self.touch = motion.Touch(self.CONTACT_N, self.CONTACT_STATES)
        self.press = motion.Press(force, gain=self.FORCE_GAIN, hi=self.MAX_OVERSHOOT, ramp_s=self.PRESS_S)  # overshoot
        self.wipe = motion.Wipe(
            self.board, self.T0[:2, 3], sweep_m, sweep_s, settle_s=self.PRESS_S, wobble_m=wobble_m, wobble_hz=wobble_hz
        )
        self.clock = motion.Clock(max_step=0.02)  # a stalled operator resumes where it was
        self.phase = "descend"
        self.z = self.T0[2, 3]
        self.offset = 0.0  # m: where the touch was against the expected surface
        self._t_lift = 0.0

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        """The leader's TCP target (4x4) at t seconds into the episode, or None when done."""
        dt = self.clock.step(t)
        felt = float(state.wrench_tcp[5])  # force along TCP z (pointing into the board)
        touching = self.touch.update(state, felt)
        T = motion.with_rotation(self.T0, motion.turn(self.T0[:3, :3], self.flat, motion.ramp(t, self.ALIGN_S)))
        if self.phase == "descend":
            if t > self.ALIGN_S * 0.5:
                self.z = self.descent.step(self.z, dt)  # slowing down where the board should be
            # A touch is a force that lasts (a jolt of the hand is not), and not below the reach.
            if touching or self.descent.reached(self.z):
                contact = float(state.tcp_pose[2]) if self.touch.count else self.z
                self.offset = contact - self.expected
                self.phase, self.press.start, self.wipe.start = "wipe", t, t
        elif self.phase == "wipe" and self.press.push >= self.MAX_OVERSHOOT - 1e-4 and felt < 0.3:
            self.phase, self.press.push = "descend", 0.0  # pressed through to the limit and felt nothing: no board
            self.z = self.expected + self.offset - self.MAX_OVERSHOOT
            self.touch.reset()
        if self.phase in ("wipe", "lift"):
            if self.phase == "wipe":
                self.press.update(felt, t, dt)
            T[0, 3], T[1, 3] = self.wipe.xy(t)
            self.z = self.wipe.z(t) + self.offset - self.press.push  # along the seen slope
            if self.phase == "wipe" and self.wipe.done(t):
                self.phase, self._t_lift = "lift", t
            if self.phase == "lift":
                lift = motion.ramp(t, self.LIFT_S, self._t_lift)
                self.press.push *= 1.0 - lift
                self.z = self.wipe.z(t) + self.offset - self.press.push + self.LIFT_M * lift
                if lift >= 1.0:
                    return None
        T[2, 3] = self.z
        return T


class CupDispenseOperator:
    """Cup dispense: over the button, touch it, press it to the middle of the band, hold.

    The button's depth is what the operator watches (here: how far the fingertips went past the
    touch point); the force it takes depends on the dispenser's spring, so the press is
    regulated on depth, slowly, with the felt force kept well below the task's limit.
    """

    task = "cup_dispense"
    ALIGN_S = 0.5  # s: over the button first
    FAST, SLOW = 0.025, 0.008  # m/s: down, slowly after the first SLOW_AFTER
    SLOW_AFTER = 0.025  # m: the fingertips start 4-5 cm above the button
    REACH = 0.09  # m: no deeper than this without a touch
    DEPTH = 0.015  # m: the middle of the band
    DEPTH_GAIN = 3.0  # 1/s: overshoot grows by this times the depth error per second
    MAX_OVERSHOOT = 0.05  # m
    FORCE_LIMIT = 24.0  # N: never press harder (the task fails above 30 N)
    HOLD_S = 12.0  # s pressed
    LIFT_M, LIFT_S = 0.04, 1.0

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        self.T0 = np.array(T0, dtype=float)
        button, _ = motion.scene_object(scene, "dispenser_button", self.task, WHO)
        self.xy = button[:2, 3] + rng.uniform(-0.002, 0.002, 2)
        depth_goal = float(self.DEPTH + rng.uniform(-0.0015, 0.0015))
        ramp_s = float(rng.uniform(1.2, 2.0))
        self.gripper = 0.0  # closed fingertips press like one
        z0 = self.T0[2, 3]
        self.descent = motion.Descent(z0, z0 - self.SLOW_AFTER, z0 - self.REACH, self.FAST, self.SLOW)
        self.touch = motion.Touch()
        self.press = motion.Press(
            depth_goal, gain=self.DEPTH_GAIN, hi=self.MAX_OVERSHOOT, ramp_s=ramp_s, force_limit=self.FORCE_LIMIT
        )
        self.clock = motion.Clock(max_step=0.02)
        self.phase, self.z, self.contact_z = "align", z0, 0.0
        self._t_lift = 0.0

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        dt = self.clock.step(t)
        felt = float(state.wrench_tcp[5])
        touching = self.touch.update(state, felt)
        xy = motion.blend(self.T0[:2, 3], self.xy, motion.ramp(t, self.ALIGN_S))
        if self.phase == "align" and t >= self.ALIGN_S:
            self.phase = "descend"
        elif self.phase == "descend":
            self.z = self.descent.step(self.z, dt)
            if touching or self.descent.reached(self.z):
                self.contact_z, self.phase, self.press.start = float(state.tcp_pose[2]), "press", t
        elif self.phase == "press":
            self.press.update(self.contact_z - float(state.tcp_pose[2]), t, dt, felt)  # on the depth
            self.z = self.contact_z - self.press.goal_at(t) - self.press.push
            if t - self.press.start > self.HOLD_S:
                self.phase, self._t_lift = "lift", t
        elif self.phase == "lift":
            s = motion.ramp(t, self.LIFT_S, self._t_lift)
            self.z = self.contact_z + self.LIFT_M * s
            if s >= 1.0:
                return None
        return motion.pose(self.T0[:3, :3], [xy[0], xy[1], self.z])


class PickPlaceOperator:
    """Pick and place: over the cube with the fingers turned to its faces, down, close, lift,
    carry over the target square, set it down, open, lift away. Positions from what the
    operator sees (…/scene/objects)."""

    task = "pick_place"
    HOVER = 0.1  # m above the table
    OPEN, CLOSED = GRIPPER_MAX_M, 0.0
    # A smoothstep move peaks at 1.5x its mean speed: at most PEAK_SPEED (the follower refuses
    # targets that run away from its reference, which moves at most 0.25 m/s).
    PEAK_SPEED = 0.2  # m/s

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        self.T0 = np.array(T0, dtype=float)
        cube, half = motion.scene_object(scene, "cube", self.task, WHO)
        target, _ = motion.scene_object(scene, "target", self.task, WHO)
        half = float(half[2])
        R = motion.facing(cube, self.T0[:3, :3])

        def at(xy, z):
            return motion.pose(R, [xy[0], xy[1], z])

        c, g = cube[:2, 3], target[:2, 3] + rng.uniform(-0.015, 0.015, 2)
        table = float(cube[2, 3]) - half
        hover = table + self.HOVER
        speed = float(rng.uniform(0.8, 1.2))  # operators differ in pace
        to_cube = motion.move_seconds(self.T0[:2, 3], c, 1.0 * speed, self.PEAK_SPEED)
        to_target = motion.move_seconds(c, g, 1.5 * speed, self.PEAK_SPEED)
        # The last 3 cm down slowly, as a hand does near the table.
        self.plan = (
            motion.Waypoints(self.T0, self.OPEN)
            .approach(
                at(c, table + half), over_z=hover, via=at(c, table + half + 0.03), seconds=(to_cube, 0.8 * speed, 1.0)
            )
            .grip(0.8, self.CLOSED)
            .retreat(hover, 1.0 * speed, phase="lift")
            .approach(
                at(g, table + half + 0.005),
                over_z=hover,
                via=at(g, table + half + 0.03),
                seconds=(to_target, 0.6 * speed, 0.8),
            )
            .release(0.6, self.OPEN, up_z=hover, up_s=0.8 * speed)
        )
        self.gripper = self.OPEN
        self.phase = "approach"

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        seg = self.plan.segment(t)
        if seg is None:
            return None
        T, self.gripper = self.plan.at(t)
        self.phase = seg.phase
        return T


class PivotOperator:
    """Pivot: push the box's far end face toward the fixture at mid height, following the face
    as the box turns about its bottom edge at the lip. The push force comes from leading the
    follower past the face (its compliance turns that into force)."""

    task = "pivot"
    HEIGHT = 0.035  # m above the table: above the box's middle, for a lever about the bottom edge
    FINGER_OFFSET = FINGER_FACE_M
    FOLLOWER_K = 800.0  # N/m: what leading the follower by 1 mm is worth
    ARRIVED_M = 0.004  # m: the follower is at the start of the push
    CLEAR_M = 0.06  # m off the face where the fingers come down beside the box
    WAIT_S = 3.0  # s: at most this long
    TILT = np.radians(95.0)  # the face turned this far: the box stands on its end

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        self.T0 = np.array(T0, dtype=float)
        box, box_half = motion.scene_object(scene, "pivot_box", self.task, WHO)
        lip, lip_half = motion.scene_object(scene, "pivot_lip", self.task, WHO)
        self.force = float(rng.uniform(10.0, 14.0))  # N: a firm push (the box weighs up to 0.35 kg)
        self.push_s = float(rng.uniform(7.0, 9.0))
        self.height = self.HEIGHT + float(rng.uniform(-0.003, 0.003))
        self.gripper = 0.0
        # The box turns about the lip's +x face, on the table.
        edge_x, edge_z = lip[0, 3] + lip_half[0], lip[2, 3] - lip_half[2]
        self.face = motion.HingedFace(edge_x, edge_z, float(box[1, 3]), 2.0 * float(box_half[0]), self.height)
        # Down well clear of the face, then in to it: a replay in a scene whose box is longer than
        # the one demonstrated must meet the face, not land on the box's top.
        start, clear = self._tcp_at(0.0, lead=-0.01), self._tcp_at(0.0, lead=-self.CLEAR_M)
        self.approach = motion.Waypoints(self.T0).approach(
            start, over_z=self.T0[2, 3], via=clear, seconds=(0.6, 0.8, 0.6)
        )
        self._t_push: float | None = None
        self.phase = "approach"

    def _tcp_at(self, th: float, lead: float) -> np.ndarray:
        """The TCP for the face turned by th, `lead` m past the face along its inward normal."""
        return self.face.tcp(self.T0[:3, :3], th, self.FINGER_OFFSET - lead)

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        if t <= self.approach.end:
            return self.approach.at(t)[0]
        if self._t_push is None:
            # Push only once the follower is down beside the face (a lagging arm would ride over the box).
            start = self.approach.last[0]
            arrived = np.linalg.norm(np.asarray(state.tcp_pose[:3]) - start[:3, 3]) < self.ARRIVED_M
            if not arrived and t < self.approach.end + self.WAIT_S:
                return start
            self._t_push, self.phase = t, "push"
        u = (t - self._t_push) / self.push_s
        if u > 1.15:
            return None
        lead = 0.004 + self.force / self.FOLLOWER_K * chunks.smoothstep(u * 8.0)  # the force ramps in
        return self._tcp_at(self.TILT * min(1.0, u * 1.1), lead)


OPERATORS = {
    "erase": EraseOperator,
    "cup_dispense": CupDispenseOperator,
    "pick_place": PickPlaceOperator,
    "pivot": PivotOperator,
}


def make_operator(
    task: str, first_state: RobotState, rng: np.random.Generator, scene: SceneObjects | None = None
) -> Operator:
    """The task's operator, starting from the follower's first state and the scene it sees."""
    if task not in OPERATORS:
        known = ", ".join(sorted(OPERATORS))
        raise ValueError(f"no scripted operator for task {task!r} yet (scripted operators: {known})")
    return OPERATORS[task](se3.pose_to_matrix(first_state.tcp_pose), rng, scene)
