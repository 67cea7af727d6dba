"""Scripted operators: what a human does through the teleop interface, as a program.

An operator sees what a human at the leader sees and feels: the follower's TCP pose and the
contact wrench on `…/robot/state` (the haptic feedback). It answers with leader targets
(`TeleopTarget`), which the controller in `--teleop` mode follows with slight compliance; it
never touches the simulation. Contact force is made the way an operator makes it: by moving
the leader past the surface until the felt force is right (the follower's compliance turns
that overshoot into force), with the overshoot regulated on the felt force.

Each operator is seeded: force, speed and path vary from demonstration to demonstration, so
a batch of demonstrations covers a range of the task rather than one trajectory.
"""

from __future__ import annotations

import numpy as np

from shared import chunks, se3
from shared.messages import RobotState, SceneObjects


class Board:
    """The board's top plane as the operator sees it (…/scene/objects: a noisy estimate)."""

    def __init__(self, scene: SceneObjects | None) -> None:
        if scene is None or "board" not in scene.names:
            raise ValueError("erase: the operator needs to see the board (…/scene/objects)")
        T = scene.pose("board")
        half = scene.sizes[scene.names.index("board")]
        self.R = T[:3, :3]
        self.normal = self.R[:, 2]
        self.top = T[:3, 3] + self.normal * float(half[2])

    def z(self, x: float, y: float) -> float:
        n, t = self.normal, self.top
        return float(t[2] - (n[0] * (x - t[0]) + n[1] * (y - t[1])) / n[2])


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
    FACE = 0.01  # m: the eraser's face below the TCP (the tool the operator holds)
    FORCE_GAIN = 0.004  # m of overshoot per N of force error per second
    MAX_OVERSHOOT = 0.03  # m past the surface

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        self.T0 = np.array(T0, dtype=float)
        self.board = Board(scene)
        self.R = self.board.R @ self.T0[:3, :3]  # tilted with the board it sees
        self.force = float(rng.uniform(11.0, 15.0))  # N: firm, inside the wiping band (4-30 N)
        self.sweep_m = float(0.24 + rng.uniform(0.0, 0.02))
        self.sweep_s = float(rng.uniform(6.0, 8.0))
        self.wobble_m = float(rng.uniform(0.0, 0.004))  # a hand does not wipe in a straight line
        self.wobble_hz = float(rng.uniform(0.3, 0.8))
        self.gripper = 0.04
        self.phase = "descend"
        self.z = self.T0[2, 3]
        self.offset = 0.0  # m: where the touch was against the expected surface
        self.overshoot = 0.0
        self._t_phase = 0.0
        self._t_last = 0.0
        self._last_stamp = -1
        self._touching = 0  # consecutive states with a felt force above CONTACT_N

    def _surface(self, x: float, y: float) -> float:
        """TCP height with the eraser face on the seen board at (x, y)."""
        return self.board.z(x, y) + self.FACE

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        """The leader's TCP target (4x4) at t seconds into the episode, or None when done."""
        # A stalled operator resumes where it was: no leap of the target after a pause.
        dt, self._t_last = min(max(0.0, t - self._t_last), 0.02), t
        felt = float(state.wrench_tcp[5])  # force along TCP z (pointing into the board)
        if state.stamp_ns != self._last_stamp:  # a new state: count how long the touch lasts
            self._last_stamp = state.stamp_ns
            self._touching = self._touching + 1 if felt > self.CONTACT_N else 0
        T = self.T0.copy()
        T[:3, :3] = se3.interpolate_pose(self.T0, _with_rotation(self.T0, self.R), chunks.smoothstep(t / self.ALIGN_S))[
            :3, :3
        ]
        x, y = T[0, 3], T[1, 3]
        if self.phase == "descend":
            expected = self._surface(x, y)
            near = self.z < expected + self.SLOW_ABOVE  # slow down where the board should be
            if t > self.ALIGN_S * 0.5:
                self.z -= (self.TOUCH_SPEED if near else self.DESCENT_SPEED) * dt
            # A touch is a force that lasts (a jolt of the hand is not), and not below the reach.
            if self._touching >= self.CONTACT_STATES or self.z < expected - self.REACH_BELOW:
                contact = float(state.tcp_pose[2]) if self._touching else self.z
                self.offset = contact - expected
                self.phase, self._t_phase = "wipe", t
        elif self.phase == "wipe" and self.overshoot >= self.MAX_OVERSHOOT - 1e-4 and felt < 0.3:
            self.phase, self.overshoot = "descend", 0.0  # pressed through to the limit and felt nothing: no board
            self.z, self._touching = self._surface(x, y) + self.offset - self.MAX_OVERSHOOT, 0
        if self.phase in ("wipe", "lift"):
            s = (t - self._t_phase) / 0.6  # the force ramps in over 0.6 s
            goal = self.force * chunks.smoothstep(s)
            if self.phase == "wipe":
                step = self.FORCE_GAIN * (goal - felt) * dt
                self.overshoot = float(np.clip(self.overshoot + step, 0.0, self.MAX_OVERSHOOT))
            u = (t - self._t_phase - 0.6) / self.sweep_s
            T[0, 3] += self.sweep_m * chunks.smoothstep(u)
            T[1, 3] += self.wobble_m * np.sin(2 * np.pi * self.wobble_hz * max(0.0, t - self._t_phase))
            self.z = self._surface(T[0, 3], T[1, 3]) + self.offset - self.overshoot  # along the seen slope
            if self.phase == "wipe" and u >= 1.0:
                self.phase, self._t_lift = "lift", t
            if self.phase == "lift":
                lift = chunks.smoothstep((t - self._t_lift) / 1.0)
                self.overshoot *= 1.0 - lift
                self.z = self._surface(T[0, 3], T[1, 3]) + self.offset - self.overshoot + 0.05 * lift
                if lift >= 1.0:
                    return None
        T[2, 3] = self.z
        return T


def _with_rotation(T: np.ndarray, R: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[:3, :3] = R
    return out


class Touch:
    """Feeling for a contact: a felt force above `newtons` over `states` consecutive states."""

    def __init__(self, newtons: float = 1.5, states: int = 3) -> None:
        self.newtons, self.states = newtons, states
        self._stamp, self._count = -1, 0

    def update(self, state: RobotState, felt: float) -> bool:
        if state.stamp_ns != self._stamp:
            self._stamp = state.stamp_ns
            self._count = self._count + 1 if felt > self.newtons else 0
        return self._count >= self.states


class Waypoints:
    """A sequence of (duration, pose, gripper) segments, each a smooth geodesic move from the last."""

    def __init__(self, T0: np.ndarray, gripper0: float) -> None:
        self.segments: list[tuple[float, float, np.ndarray, np.ndarray, float]] = []
        self._end, self._T, self._g = 0.0, np.array(T0, dtype=float), gripper0

    def add(self, seconds: float, T: np.ndarray | None = None, gripper: float | None = None) -> Waypoints:
        T = self._T if T is None else np.array(T, dtype=float)
        self.segments.append((self._end, self._end + seconds, self._T, T, self._g if gripper is None else gripper))
        self._end, self._T = self._end + seconds, T
        self._g = self._g if gripper is None else gripper
        return self

    @property
    def duration(self) -> float:
        return self._end

    def at(self, t: float) -> tuple[np.ndarray, float] | None:
        for start, end, A, B, g in self.segments:
            if t <= end:
                return se3.interpolate_pose(A, B, chunks.smoothstep((t - start) / (end - start))), g
        return None


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class CupDispenseOperator:
    """Cup dispense: over the button, touch it, press it to the middle of the band, hold.

    The button's depth is what the operator watches (here: how far the fingertips went past the
    touch point); the force it takes depends on the dispenser's spring, so the press is
    regulated on depth, slowly, with the felt force kept well below the task's limit.
    """

    task = "cup_dispense"
    DEPTH = 0.015  # m: the middle of the band
    DEPTH_GAIN = 3.0  # 1/s: overshoot grows by this times the depth error per second
    FORCE_LIMIT = 24.0  # N: never press harder (the task fails above 30 N)

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        if scene is None or "dispenser_button" not in scene.names:
            raise ValueError("cup_dispense: the operator needs to see the dispenser button (…/scene/objects)")
        self.T0 = np.array(T0, dtype=float)
        button = scene.pose("dispenser_button")
        self.xy = button[:2, 3] + rng.uniform(-0.002, 0.002, 2)
        self.depth_goal = float(self.DEPTH + rng.uniform(-0.0015, 0.0015))
        self.ramp_s = float(rng.uniform(1.2, 2.0))
        self.gripper = 0.0  # closed fingertips press like one
        self.phase, self.touch = "align", Touch()
        self.z, self.contact_z, self.overshoot = self.T0[2, 3], 0.0, 0.0
        self._t_last = self._t_phase = 0.0

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        dt, self._t_last = min(max(0.0, t - self._t_last), 0.02), t
        felt = float(state.wrench_tcp[5])
        touching = self.touch.update(state, felt)
        T = self.T0.copy()
        s_align = chunks.smoothstep(t / 0.5)
        T[:2, 3] = (1 - s_align) * self.T0[:2, 3] + s_align * self.xy
        if self.phase == "align" and t >= 0.5:
            self.phase = "descend"
        elif self.phase == "descend":
            near = self.T0[2, 3] - self.z > 0.025  # the fingertips start 4-5 cm above the button
            self.z -= (0.008 if near else 0.025) * dt
            if touching or self.T0[2, 3] - self.z > 0.09:
                self.contact_z, self.phase, self._t_phase = float(state.tcp_pose[2]), "press", t
        elif self.phase == "press":
            goal = self.depth_goal * chunks.smoothstep((t - self._t_phase) / self.ramp_s)
            depth = self.contact_z - float(state.tcp_pose[2])
            if felt < self.FORCE_LIMIT or depth > goal:
                self.overshoot = float(np.clip(self.overshoot + self.DEPTH_GAIN * (goal - depth) * dt, 0.0, 0.05))
            self.z = self.contact_z - goal - self.overshoot
            if t - self._t_phase > 12.0:
                self.phase, self._t_phase = "lift", t
        elif self.phase == "lift":
            s = chunks.smoothstep((t - self._t_phase) / 1.0)
            self.z = self.contact_z + 0.04 * s
            if s >= 1.0:
                return None
        T[2, 3] = self.z
        return T


class PickPlaceOperator:
    """Pick and place: over the cube with the fingers turned to its faces, down, close, lift,
    carry over the target square, set it down, open, lift away. Positions from what the
    operator sees (…/scene/objects)."""

    task = "pick_place"
    PEAK_SPEED = 0.2  # m/s

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        if scene is None or not {"cube", "target"} <= set(scene.names):
            raise ValueError("pick_place: the operator needs to see the cube and the target (…/scene/objects)")
        self.T0 = np.array(T0, dtype=float)
        cube, target = scene.pose("cube"), scene.pose("target")
        half = float(scene.sizes[scene.names.index("cube")][2])
        yaw = float(np.arctan2(cube[1, 0], cube[0, 0]))
        yaw = (yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4  # the cube is 90-degree symmetric
        R = _rot_z(yaw) @ self.T0[:3, :3]
        hover = 0.1

        def pose(xy, z, rot=R):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = rot, [xy[0], xy[1], z]
            return T

        c, g = cube[:2, 3], target[:2, 3] + rng.uniform(-0.015, 0.015, 2)
        table = float(cube[2, 3]) - half
        speed = float(rng.uniform(0.8, 1.2))  # operators differ in pace

        def travel(a, b, seconds: float) -> float:
            # A smoothstep move peaks at 1.5x its mean speed: at most PEAK_SPEED (the follower
            # refuses targets that run away from its reference, which moves at most 0.25 m/s).
            return max(seconds, 1.5 * float(np.linalg.norm(np.asarray(b) - np.asarray(a))) / self.PEAK_SPEED)

        self.plan = (
            Waypoints(self.T0, 0.08)
            .add(travel(self.T0[:2, 3], c, 1.0 * speed), pose(c, table + hover))
            .add(0.8 * speed, pose(c, table + half + 0.03))
            .add(1.0, pose(c, table + half))  # the last 3 cm slowly, as a hand does near the table
            .add(0.8, gripper=0.0)
            .add(1.0 * speed, pose(c, table + hover))
            .add(travel(c, g, 1.5 * speed), pose(g, table + hover))
            .add(0.6 * speed, pose(g, table + half + 0.03))
            .add(0.8, pose(g, table + half + 0.005))
            .add(0.6, gripper=0.08)
            .add(0.8 * speed, pose(g, table + hover))
        )
        self.gripper = 0.08

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        at = self.plan.at(t)
        if at is None:
            return None
        T, self.gripper = at
        return T


class PivotOperator:
    """Pivot: push the box's far end face toward the fixture at mid height, following the face
    as the box turns about its bottom edge at the lip. The push force comes from leading the
    follower past the face (its compliance turns that into force)."""

    task = "pivot"
    HEIGHT = 0.035  # m above the table: above the box's middle, for a lever about the bottom edge
    FINGER_OFFSET = 0.012  # m from the TCP to the closed fingers' pushing face
    FOLLOWER_K = 800.0  # N/m: what leading the follower by 1 mm is worth
    ARRIVED_M = 0.004  # m: the follower is at the start of the push
    WAIT_S = 3.0  # s: at most this long

    def __init__(self, T0: np.ndarray, rng: np.random.Generator, scene: SceneObjects | None = None) -> None:
        if scene is None or not {"pivot_box", "pivot_lip"} <= set(scene.names):
            raise ValueError("pivot: the operator needs to see the box and the fixture (…/scene/objects)")
        self.T0 = np.array(T0, dtype=float)
        box, lip = scene.pose("pivot_box"), scene.pose("pivot_lip")
        lip_size = scene.sizes[scene.names.index("pivot_lip")]
        self.length = 2.0 * float(scene.sizes[scene.names.index("pivot_box")][0])
        self.edge = np.array([lip[0, 3] + lip_size[0], lip[2, 3] - lip_size[2]])  # lip's +x face, on the table
        self.y = float(box[1, 3])
        self.force = float(rng.uniform(10.0, 14.0))  # N: a firm push (the box weighs up to 0.35 kg)
        self.push_s = float(rng.uniform(7.0, 9.0))
        self.height = self.HEIGHT + float(rng.uniform(-0.003, 0.003))
        self.gripper = 0.0
        r, phi0 = np.hypot(self.length, self.height), np.arctan2(self.height, self.length)
        self._r, self._phi0 = r, phi0
        start = self._tcp_at(0.0, lead=-0.01)
        above = start.copy()
        above[2, 3] = self.T0[2, 3]
        self.approach = Waypoints(self.T0, 0.0).add(0.6, above).add(1.0, start)
        self._t_push: float | None = None

    def _tcp_at(self, th: float, lead: float) -> np.ndarray:
        """The TCP for the face turned by th, `lead` m past the face along its inward normal."""
        normal = np.array([np.cos(th), 0.0, np.sin(th)])
        contact = np.array(
            [self.edge[0] + self._r * np.cos(self._phi0 + th), self.y, self.edge[1] + self._r * np.sin(self._phi0 + th)]
        )
        T = self.T0.copy()
        T[:3, 3] = contact + normal * (self.FINGER_OFFSET - lead)
        return T

    def target(self, t: float, state: RobotState, scene: SceneObjects | None = None) -> np.ndarray | None:
        if t <= self.approach.duration:
            return self.approach.at(t)[0]
        if self._t_push is None:
            # Push only once the follower is down beside the face (a lagging arm would ride over the box).
            start = self.approach.at(self.approach.duration)[0]
            arrived = np.linalg.norm(np.asarray(state.tcp_pose[:3]) - start[:3, 3]) < self.ARRIVED_M
            if not arrived and t < self.approach.duration + self.WAIT_S:
                return start
            self._t_push = t
        u = (t - self._t_push) / self.push_s
        if u > 1.15:
            return None
        th = np.radians(95.0) * min(1.0, u * 1.1)
        lead = 0.004 + self.force / self.FOLLOWER_K * chunks.smoothstep(u * 8.0)  # the force ramps in
        return self._tcp_at(th, lead)


OPERATORS = {
    "erase": EraseOperator,
    "cup_dispense": CupDispenseOperator,
    "pick_place": PickPlaceOperator,
    "pivot": PivotOperator,
}


def make_operator(task: str, first_state: RobotState, rng: np.random.Generator, scene: SceneObjects | None = None):
    """The task's operator, starting from the follower's first state and the scene it sees."""
    if task not in OPERATORS:
        known = ", ".join(sorted(OPERATORS))
        raise ValueError(f"no scripted operator for task {task!r} yet (scripted operators: {known})")
    return OPERATORS[task](se3.pose_to_matrix(first_state.tcp_pose), rng, scene)
