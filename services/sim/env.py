"""The in-process sim API: `reset(task, seed)`, `step(torque, gripper)`, `state()`, `render(camera)`,
`status()`. One `step` is one 1 ms physics step (lockstep: time advances only per command).

The controller's in-process backend, the evaluation and the zenoh service all drive this.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from services.sim.model import CAMERA_GEOMS, CAMERAS, READY_Q, SceneOptions, fr3_spec
from services.sim.render import CameraRenderer
from services.sim.robot import RobotInterface, SafetyThresholds
from services.sim.tasks import TASKS, Task, task_class
from services.sim.tasks.base import PERCEPTION_POS_M, PERCEPTION_ROT_DEG
from shared import se3
from shared.messages import CameraFrame, RobotState, SceneObjects, TaskStatus

PERTURB_STREAM = 1_000_003  # seed-stream tags: perturbation and perception draw apart from the scene
PERCEPTION_STREAM = 1_000_033


class SimEnv:
    def __init__(
        self,
        task: str = "erase",
        seed: int = 0,
        *,
        options: SceneOptions | None = None,
        safety: SafetyThresholds | None = None,
        camera_hz: float = 10.0,
        cameras: tuple[str, ...] = CAMERAS,
        perturb: int | None = None,
        shift: dict[str, float] | None = None,
    ) -> None:
        unknown = set(cameras) - set(CAMERAS)
        if unknown:
            raise ValueError(f"unknown camera(s) {sorted(unknown)}; valid cameras: {', '.join(CAMERAS)}")
        if camera_hz <= 0:
            raise ValueError("camera_hz must be positive")
        self.options = options or SceneOptions()
        if self.options.camera_geoms not in CAMERA_GEOMS:
            raise ValueError(
                f"unknown camera_geoms {self.options.camera_geoms!r}; choose one of {', '.join(CAMERA_GEOMS)}"
            )
        self.safety = safety or SafetyThresholds()
        self.camera_hz = camera_hz
        self.cameras = tuple(cameras)
        self._renderer: CameraRenderer | None = None
        self.task_id = ""
        self.reset(task, seed, perturb=perturb, shift=shift)

    # --- lifecycle ----------------------------------------------------------------------
    def reset(
        self,
        task: str | None = None,
        seed: int | None = None,
        task_id: str = "",
        perturb: int | None = None,
        shift: dict[str, float] | None = None,
    ) -> RobotState:
        """A fresh scene of `task` from `seed`. `perturb` (an integer) re-draws the task's uncertain
        parameters (`Task.uncertain`, inside their declared bounds) from its own stream: the
        seed's scene displaced as far as the task declares it can be, the arm's start unchanged.
        `shift` (name -> delta, `Task.shift`) instead displaces named parameters by fixed amounts.
        What changed is in `self.perturbation` (name -> (seed's value, perturbed value))."""
        if perturb is not None and shift:
            raise ValueError("perturb and shift are exclusive: a scene is re-drawn or shifted, not both")
        name = task or self.task.name
        cls = task_class(name)
        self.seed = int(seed if seed is not None else getattr(self, "seed", 0))
        self.task: Task = cls(np.random.default_rng(self.seed))
        self.perturbation: dict[str, tuple[float, float]] = {}
        if perturb is not None:
            self.perturbation = self.task.perturb(np.random.default_rng([self.seed, PERTURB_STREAM, int(perturb)]))
        if shift:
            self.perturbation = self.task.shift(shift)
        # The perception error of this episode (its own stream: the scene is the seed's either way).
        noise = np.random.default_rng([self.seed, PERCEPTION_STREAM])
        self._scene_bias = np.eye(4)
        self._scene_bias[:3, :3] = se3.exp_so3(np.radians(noise.uniform(-PERCEPTION_ROT_DEG, PERCEPTION_ROT_DEG, 3)))
        self._scene_bias[:3, 3] = noise.uniform(-PERCEPTION_POS_M, PERCEPTION_POS_M, 3)
        self.task_id = task_id
        spec = fr3_spec(self.options)
        self.task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.robot = RobotInterface(self.model, self.data, self.safety)
        q0 = self.robot.solve_ik(self.task.start_tcp_pose(), READY_Q)
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.robot.ids.arm_qpos] = q0
        width = self.task.start_gripper_width()
        self.data.qpos[self.robot.ids.finger_qpos] = width / 2
        self.robot.command(np.zeros(7), width)
        self.task.attach(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.steps = 0  # the renderer stays: it rebinds to the new model at its next frame
        self._next_frame_step = 0
        self._wall_start = time.time_ns()
        return self.state()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- stepping -----------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def stamp_ns(self) -> int:
        """Sim time as a wall-clock-like stamp: the reset's wall time plus elapsed sim time."""
        return self._wall_start + int(round(self.data.time * 1e9))

    def step(self, torque: np.ndarray | None = None, gripper: float | None = None) -> None:
        """Hold `torque` (Nm, no gravity) for one physics step; None keeps the last command.

        Returns nothing: building a RobotState costs more than the physics step; read
        `joint_state()` every step and `state()` at the telemetry rate."""
        if torque is not None or gripper is not None:
            self.robot.command(self.robot.tau if torque is None else torque, gripper)
        else:
            self.robot.apply()
        mujoco.mj_step(self.model, self.data)
        self.steps += 1
        if self.task.outcome.state == "running":
            self.task.step(self.model, self.data)
            reflex = self.robot.check_reflex()
            if reflex:
                self.task.finish(False, f"safety_stop: {reflex}")
                self.robot.apply()  # the stop acts at once: no torque from the next step on
            elif self.data.time >= self.task.time_limit_s:
                self.task.finish(False, "timeout")

    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) of the arm, copies: the cheap per-step read for a 1 kHz controller."""
        ids = self.robot.ids
        return self.data.qpos[ids.arm_qpos].copy(), self.data.qvel[ids.arm_dof].copy()

    # --- observation --------------------------------------------------------------------
    def state(self) -> RobotState:
        r = self.robot
        mode = "safety_stop" if r.reflex else ("running" if self.task.outcome.state == "running" else "done")
        return RobotState(
            stamp_ns=self.stamp_ns,
            q=self.data.qpos[r.ids.arm_qpos],
            dq=self.data.qvel[r.ids.arm_dof],
            tau_measured=r.measured_torque(),
            tcp_pose=se3.matrix_to_pose(r.tcp_pose()),
            tcp_twist=r.tcp_twist(),
            wrench_tcp=r.wrench_tcp(),
            gripper_width=r.measured_gripper_width(),
            mode=mode,
        )

    def status(self) -> TaskStatus:
        o = self.task.outcome
        return TaskStatus(
            stamp_ns=self.stamp_ns,
            task_id=self.task_id,
            task=self.task.name,
            instruction=self.task.instruction,
            state=o.state,
            metric=o.metric,
            reason=o.reason,
            elapsed_s=self.time_s,
            source="sim",
        )

    def scene(self) -> SceneObjects:
        """The task's visible objects (`Task.visible` geoms): poses and sizes, as a perception system
        estimates them: every pose off by this episode's constant error (up to
        `PERCEPTION_POS_M` per axis and `PERCEPTION_ROT_DEG` about each axis, rotated about the
        object's centre; sizes exact). What …/scene/objects carries and operators and scripted
        policies plan from; `true_scene` is the exact one."""
        exact = self.true_scene()
        B = self._scene_bias
        poses = []
        for pose in exact.poses:
            T = se3.pose_to_matrix(pose)
            T[:3, :3] = B[:3, :3] @ T[:3, :3]
            T[:3, 3] = T[:3, 3] + B[:3, 3]
            poses.append(se3.matrix_to_pose(T))
        return exact.model_copy(update={"poses": np.array(poses).reshape(exact.count, 7)})

    def true_scene(self) -> SceneObjects:
        """The visible objects' exact poses and sizes (tests, figures; no policy sees this)."""
        m, d = self.model, self.data
        names, poses, sizes = [], [], []
        for name in self.task.visible:
            g = m.geom(name).id
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
            size = m.geom_size[g].copy()
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CYLINDER:
                size = np.array([size[0], size[0], size[1]])
            names.append(name)
            poses.append(se3.matrix_to_pose(T))
            sizes.append(size)
        n = len(names)
        return SceneObjects(
            stamp_ns=self.stamp_ns,
            count=n,
            names=names,
            poses=np.array(poses).reshape(n, 7),
            sizes=np.array(sizes).reshape(n, 3),
        )

    def render(self, camera: str) -> CameraFrame:
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; valid cameras: {', '.join(CAMERAS)}")
        if self._renderer is None:
            self._renderer = CameraRenderer(
                self.options.width, self.options.height, CAMERA_GEOMS[self.options.camera_geoms]
            )
        img = self._renderer.render(self.model, self.data, camera)
        return CameraFrame(stamp_ns=self.stamp_ns, name=camera, width=img.shape[1], height=img.shape[0], data=img)

    def frames_due(self) -> list[CameraFrame]:
        """The camera frames due at the current sim time (each camera at `camera_hz`)."""
        if self.steps < self._next_frame_step:
            return []
        period_steps = max(1, int(round(1.0 / (self.camera_hz * self.model.opt.timestep))))
        self._next_frame_step = self.steps + period_steps
        return [self.render(c) for c in self.cameras]

    @staticmethod
    def task_names() -> list[str]:
        return sorted(TASKS)
