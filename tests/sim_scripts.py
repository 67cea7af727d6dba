"""A small task-space impedance loop written for the sim tests (not the project's controller):
it lets the tests move the TCP and press with a chosen force through the sim's torque interface."""

import mujoco
import numpy as np

from shared import se3

ZERO3 = np.zeros(3)


class ScriptedArm:
    __test__ = False

    def __init__(self, env, kp=800.0, kr=40.0):
        self.env, self.kp, self.kr = env, kp, kr
        m = env.model
        self.jacp, self.jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))

    def torque(self, p_des, R_des, force=ZERO3):
        """tau = J^T [kr * rot_err - dr * w ; kp (p_des - p) - dp v + force] (base frame), plus joint damping."""
        env = self.env
        ids = env.robot.ids
        T = env.robot.tcp_pose()
        mujoco.mj_jacSite(env.model, env.data, self.jacp, self.jacr, ids.tcp_site)
        Jp, Jr = self.jacp[:, ids.arm_dof], self.jacr[:, ids.arm_dof]
        dq = env.data.qvel[ids.arm_dof]
        v, w = Jp @ dq, Jr @ dq
        rot_err = T[:3, :3] @ se3.log_so3(T[:3, :3].T @ R_des)
        F = self.kp * (np.asarray(p_des) - T[:3, 3]) - 2 * np.sqrt(self.kp) * 1.5 * v + force
        M = self.kr * rot_err - 2 * np.sqrt(self.kr) * 0.5 * w
        return Jp.T @ F + Jr.T @ M - 0.5 * dq

    def hold(self, p_des, R_des, seconds, force=ZERO3, gripper=None, until=None):
        for _ in range(int(seconds / self.env.model.opt.timestep)):
            self.env.step(self.torque(p_des, R_des, force), gripper)
            if until is not None and until():
                return True
        return False

    def move(self, p_from, p_to, R, seconds, force=ZERO3, gripper=None):
        n = int(seconds / self.env.model.opt.timestep)
        p_from, p_to = np.asarray(p_from, float), np.asarray(p_to, float)
        for i in range(n):
            s = (i + 1) / n
            s = 3 * s * s - 2 * s * s * s  # smooth start and stop
            self.env.step(self.torque(p_from + s * (p_to - p_from), R, force), gripper)
