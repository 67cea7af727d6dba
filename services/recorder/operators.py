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

from shared import se3
from shared.messages import RobotState


def smooth(s: float) -> float:
    s = min(1.0, max(0.0, s))
    return s * s * (3.0 - 2.0 * s)


class EraseOperator:
    """Erase: come down onto the board, press with a steady force, wipe along the letters, lift.

    The task starts the eraser about 5 cm above the board before the first letter, the letters
    in a row along base +x (the scene the operator sees).
    """

    task = "erase"
    CONTACT_N = 1.5  # felt force that says "touching"...
    CONTACT_STATES = 3  # ...over this many consecutive states (30 ms at 100 Hz)
    DESCENT_SPEED = 0.025  # m/s
    TOUCH_SPEED = 0.008  # m/s, the last centimetres: touch, don't hit
    SLOW_AFTER_M = 0.035  # the board is about 5 cm below the start
    FORCE_GAIN = 0.004  # m of overshoot per N of force error per second
    MAX_OVERSHOOT = 0.03  # m past the surface

    def __init__(self, T0: np.ndarray, rng: np.random.Generator) -> None:
        self.T0 = np.array(T0, dtype=float)
        self.force = float(rng.uniform(6.0, 10.0))  # N
        self.sweep_m = float(0.24 + rng.uniform(0.0, 0.02))
        self.sweep_s = float(rng.uniform(6.0, 8.0))
        self.wobble_m = float(rng.uniform(0.0, 0.004))  # a hand does not wipe in a straight line
        self.wobble_hz = float(rng.uniform(0.3, 0.8))
        self.gripper = 0.04
        self.phase = "descend"
        self.z = self.T0[2, 3]
        self.contact_z: float | None = None
        self.overshoot = 0.0
        self._t_phase = 0.0
        self._t_last = 0.0
        self._last_stamp = -1
        self._touching = 0  # consecutive states with a felt force above CONTACT_N

    def target(self, t: float, state: RobotState) -> np.ndarray | None:
        """The leader's TCP target (4x4) at t seconds into the episode, or None when done."""
        # A stalled operator resumes where it was: no leap of the target after a pause.
        dt, self._t_last = min(max(0.0, t - self._t_last), 0.02), t
        felt = float(state.wrench_tcp[5])  # force along TCP z (pointing down, into the board)
        if state.stamp_ns != self._last_stamp:  # a new state: count how long the touch lasts
            self._last_stamp = state.stamp_ns
            self._touching = self._touching + 1 if felt > self.CONTACT_N else 0
        T = self.T0.copy()
        if self.phase == "descend":
            near = self.T0[2, 3] - self.z > self.SLOW_AFTER_M  # slow down where the board should be
            self.z -= (self.TOUCH_SPEED if near else self.DESCENT_SPEED) * dt
            # A touch is a force that lasts (a jolt of the hand is not), and not below the reach.
            if self._touching >= self.CONTACT_STATES or self.z < self.T0[2, 3] - 0.08:
                self.contact_z = float(state.tcp_pose[2]) if self._touching else self.z
                self.phase, self._t_phase = "wipe", t
        elif self.phase == "wipe" and self.overshoot >= self.MAX_OVERSHOOT - 1e-4 and felt < 0.3:
            self.phase, self.overshoot = "descend", 0.0  # pressed through to the limit and felt nothing: no board
            self.z, self._touching = self.contact_z - self.MAX_OVERSHOOT, 0
        if self.phase in ("wipe", "lift"):
            s = (t - self._t_phase) / 0.6  # the force ramps in over 0.6 s
            goal = self.force * smooth(s)
            if self.phase == "wipe":
                step = self.FORCE_GAIN * (goal - felt) * dt
                self.overshoot = float(np.clip(self.overshoot + step, 0.0, self.MAX_OVERSHOOT))
            self.z = self.contact_z - self.overshoot
            u = (t - self._t_phase - 0.6) / self.sweep_s
            T[0, 3] += self.sweep_m * smooth(u)
            T[1, 3] += self.wobble_m * np.sin(2 * np.pi * self.wobble_hz * max(0.0, t - self._t_phase))
            if self.phase == "wipe" and u >= 1.0:
                self.phase, self._t_lift = "lift", t
            if self.phase == "lift":
                lift = smooth((t - self._t_lift) / 1.0)
                self.overshoot *= 1.0 - lift
                self.z = self.contact_z - self.overshoot + 0.05 * lift
                if lift >= 1.0:
                    return None
        T[2, 3] = self.z
        return T


OPERATORS = {"erase": EraseOperator}


def make_operator(task: str, first_state: RobotState, rng: np.random.Generator):
    if task not in OPERATORS:
        known = ", ".join(sorted(OPERATORS))
        raise ValueError(f"no scripted operator for task {task!r} yet (scripted operators: {known})")
    return OPERATORS[task](se3.pose_to_matrix(first_state.tcp_pose), rng)
