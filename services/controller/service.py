"""The controller as a zenoh service around `loop.ControlLoop` (backends `sim-inproc` and `sim`;
`fr3` runs its loop in its own process: `fr3.Fr3Service`).

Subscribed: MotionChunk on `…/policy/chunk` (decoded in zenoh's callback, which only queues the
chunk for the loop; undecodable payloads are dropped and counted). Published from the loop's
thread, which is cheap at these rates: RobotState at 100 Hz (TCP pose and twist from the
controller's FK, the sim's compensated F/T wrench), ControllerStatus at 10 Hz, TaskStatus of the
in-process sim at 1 Hz and on change. With the `sim` backend the sim service is the robot and
publishes RobotState and TaskStatus itself; the controller publishes only ControllerStatus.
Camera frames of the in-process sim render in their own thread from a copy of MjData (as
services/sim/server.py does), outside the 1 kHz path.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque

import numpy as np

from shared import se3
from shared.messages import ControllerStatus, FTReading, MotionChunk, RobotState, TaskCommand, TaskStatus, TeleopTarget
from shared.pubsub import MessagePublisher, OnChange, subscribe, task_summary, undeclare
from shared.service import ServiceRuntime

from .backends import Backend, JointReading
from .core import EdgeController, TickOutput
from .gic import GICGains
from .loop import ControlLoop
from .safety import SafetyLimits
from .teleop import TeleopGains

log = logging.getLogger("compvla.controller")
STATE_EVERY = 10  # ticks: 100 Hz at 1 kHz
STATUS_EVERY = 100  # ticks: 10 Hz


class ControllerService:
    def __init__(
        self,
        backend: Backend,
        rt: ServiceRuntime,
        clock: str = "realtime",
        teleop: TeleopGains | None = None,
        gains: GICGains | None = None,
        limits: SafetyLimits | None = None,
    ) -> None:
        self.backend, self.rt = backend, rt
        self.keys = rt.keys
        s = rt.session
        controller = EdgeController(gains=gains, limits=limits, teleop=teleop)
        self.loop = ControlLoop(backend, controller, clock=clock, on_tick=self._on_tick)
        env = self.env = getattr(backend, "env", None)  # the in-process sim, when there is one
        self.state_pub = MessagePublisher(s, self.keys.robot_state, first_put_wait_s=0, express=True) if env else None
        self.status_pub = MessagePublisher(s, self.keys.controller_status, first_put_wait_s=0)
        self.task_pub = MessagePublisher(s, self.keys.task_status, first_put_wait_s=0) if env else None
        self._task_news = OnChange(self.task_pub, task_summary) if env else None
        self.scene_pub = MessagePublisher(s, self.keys.scene_objects, first_put_wait_s=0) if env else None
        has_ft = env is not None and hasattr(backend, "ft_reading")
        self.ft_pub = MessagePublisher(s, self.keys.ft_raw, first_put_wait_s=0) if has_ft else None
        cameras = env.cameras if env is not None else ()
        self.camera_pubs = {c: MessagePublisher(s, self.keys.camera(c), first_put_wait_s=0) for c in cameras}
        self.dropped = 0  # undecodable or invalid chunk payloads
        # The largest per-joint torque change between two ticks, per ms of robot time, since the
        # episode started (the FCI's limit is 1 Nm per 1 ms tick): ControllerStatus.clamps.
        self._tau_prev: tuple | None = None
        self.max_torque_step = 0.0  # Nm per ms
        self.frames = None
        if self.camera_pubs:
            from services.sim.frames import FrameRenderer  # the in-process sim's API

            self.frames = FrameRenderer(env, lambda f: self.camera_pubs[f.name].put(f), name="controller-render")
        self._sub = subscribe(s, self.keys.policy_chunk, MotionChunk, self._on_chunk, on_error=self._on_bad_chunk)
        self._teleop_sub = (
            subscribe(s, self.keys.teleop_target, TeleopTarget, self._on_chunk, on_error=self._on_bad_chunk)
            if teleop is not None
            else None
        )
        # With the in-process sim the controller owns the episode: task commands reset the scene.
        self._task_commands: deque[TaskCommand] = deque(maxlen=16)
        self._task_sub = (
            subscribe(s, self.keys.task_command, TaskCommand, lambda m, _: self._task_commands.append(m))
            if env is not None
            else None
        )

    # -- zenoh callbacks: tiny ---------------------------------------------------------------
    def _on_chunk(self, chunk: MotionChunk, _sample) -> None:
        self.loop.offer_chunk(chunk)

    def _on_bad_chunk(self, exc: Exception) -> None:
        self.dropped += 1
        if self.dropped == 1 or self.dropped % 100 == 0:
            log.warning("dropped invalid chunk payload", extra={"error": str(exc), "dropped": self.dropped})

    # -- telemetry, on the loop's thread -----------------------------------------------------
    def _apply_task_command(self, cmd: TaskCommand) -> None:
        """On the loop's thread, between ticks: start/reset a scene, or stop the episode."""
        env = self.env
        if cmd.command in ("start", "reset"):
            try:
                env.reset(cmd.task or None, cmd.seed, task_id=cmd.task_id if cmd.command == "start" else "")
            except ValueError as exc:  # unknown task: say so on the task status, keep the old scene
                log.warning("task command refused", extra={"error": str(exc)})
                self.task_pub.put(
                    TaskStatus(
                        stamp_ns=self.backend.now_ns(),
                        task_id=cmd.task_id,
                        task=cmd.task,
                        instruction=cmd.instruction,
                        state="failed",
                        reason=str(exc),
                        source="controller",
                    )
                )
                return
            if cmd.instruction:
                env.task.instruction = cmd.instruction
            self.loop.controller.restart()
            self._tau_prev, self.max_torque_step = None, 0.0  # the scene reset moved the arm: a new episode
            log.info(
                "episode",
                extra={"command": cmd.command, "task": env.task.name, "seed": env.seed, "task_id": cmd.task_id},
            )
        elif cmd.command == "stop" and cmd.task_id and cmd.task_id != env.task_id:
            return  # a stop for another (an earlier, failed) task: it must not end the one running
        elif cmd.command == "stop" and env.task.outcome.state == "running":
            env.task.outcome.state, env.task.outcome.reason = "stopped", "stopped by command"
            ctrl = self.loop.controller
            tau = ctrl.safety.tau.copy()
            ctrl.restart()  # drop the episode's chunks: hold where the arm is,
            ctrl.safety.tau = tau  # ramping from the last command (a fresh safety layer starts at 0 Nm: a step)
        self._publish_task(force=True)

    def _on_tick(self, loop: ControlLoop, reading: JointReading, out: TickOutput) -> None:
        prev = self._tau_prev
        if prev is not None:
            step = float(np.abs(out.tau - prev[0]).max()) / max((reading.t_ns - prev[1]) * 1e-6, 1.0)
            if step > self.max_torque_step:
                self.max_torque_step = step
        self._tau_prev = (out.tau, reading.t_ns)
        while self._task_commands:
            self._apply_task_command(self._task_commands.popleft())
        n = loop.ticks
        if self.state_pub is not None and n % STATE_EVERY == 0:
            self.state_pub.put(self.robot_state(reading, out))
            if self.ft_pub is not None:
                self.ft_pub.put(FTReading(stamp_ns=reading.t_ns, **self.backend.ft_reading()))
        if n % STATUS_EVERY == 0:
            self.status_pub.put(self.status())
            self._publish_task()
            if self.scene_pub is not None:
                self.scene_pub.put(self.env.scene())
        if self.frames is not None:
            self.frames.maybe_snapshot()

    def robot_state(self, reading: JointReading, out: TickOutput) -> RobotState:
        kin = self.loop.controller.kinematics
        b = self.backend
        mode = self.loop.controller.safety.mode
        return RobotState(
            stamp_ns=reading.t_ns,
            q=reading.q,
            dq=reading.dq,
            tau_measured=b.tau_measured(),
            tcp_pose=se3.matrix_to_pose(kin.T),
            tcp_twist=kin.V,
            wrench_tcp=b.wrench(),
            gripper_width=b.gripper_width(),
            mode="safety_stop" if b.error() else mode,
            energy_tank_j=self.loop.controller.safety.energy_level_j,
        )

    def status(self) -> ControllerStatus:
        loop, ctrl = self.loop, self.loop.controller
        st = loop.stats()
        now = self.backend.now_ns()
        obs = ctrl.source.obs_stamp_ns
        mode = ctrl.safety.mode
        return ControllerStatus(
            stamp_ns=now,
            mode=mode if mode in ("idle", "hold", "tracking", "fault") else "idle",
            backend=self.backend.name,
            chunk_seq=ctrl.source.seq,
            chunk_age_ms=(now - obs) / 1e6 if obs >= 0 else 0.0,
            **st.timing(),
            clamps={
                **ctrl.safety.clamps,
                "chunks_rejected": st.chunks_rejected,
                "payloads_dropped": self.dropped,
                "max_torque_step_mNm_per_ms": int(math.ceil(self.max_torque_step * 1e3 - 1e-6)),
                **({"network_misses": self.backend.misses} if hasattr(self.backend, "misses") else {}),
            },
            faults=list(ctrl.safety.faults),
            reason=(ctrl.last_rejection or ctrl.source.reason)[:1000],
            energy_tank_j=ctrl.safety.energy_level_j,
            energy_tank_max_j=ctrl.safety.limits.tank_max_j if ctrl.safety.limits.energy_tank else 0.0,
        )

    def _publish_task(self, force: bool = False) -> None:
        if self.env is None:
            return
        self._task_news.put(self.env.status(), force)

    def run(self) -> None:
        log.info("serving", extra={"backend": self.backend.name, "clock": self.loop.clock})
        # The tasks this scene offers, for the gateway to refuse others with the list.
        tasks = {"tasks": ",".join(self.env.task_names())} if self.env is not None else {}
        self.rt.set_health("ok", backend=self.backend.name, clock=self.loop.clock, **tasks)
        self._publish_task(force=True)
        if self.frames is not None:
            self.frames.start()
        try:
            self.loop.run(stop=self.rt.stop_event)
        finally:
            self.rt.stop_event.set()
            if self.frames is not None:
                self.frames.stop()

    def close(self) -> None:
        undeclare(self._sub, self._teleop_sub, self._task_sub)
        undeclare(self.state_pub, self.status_pub, self.task_pub, self.ft_pub, self.scene_pub)
        undeclare(list(self.camera_pubs.values()))
        self.backend.close()


class TaskAcknowledger:
    """Task starts and stops for a controller without a scene of its own (`--backend fr3`): a start
    with a task id is acknowledged on `…/task/status` (state running, source "controller") so that
    the gateway and the policy run it, and republished at 1 Hz; a stop naming it (or none) ends it
    as stopped. The outcome of a real task is the operator's to judge (stop), not the controller's.
    With a scene (sim-inproc, the sim service) the scene's own status is the acknowledgement."""

    def __init__(self, session, keys, now_ns=time.time_ns) -> None:
        import threading

        self._now_ns = now_ns
        self._pub = MessagePublisher(session, keys.task_status, first_put_wait_s=0)
        self._current: TaskStatus | None = None
        self._started = 0.0
        self._stop = threading.Event()
        self._sub = subscribe(session, keys.task_command, TaskCommand, self._on_command)
        self._thread = threading.Thread(target=self._republish, name="task-ack", daemon=True)
        self._thread.start()

    def _on_command(self, cmd: TaskCommand, _sample) -> None:
        cur = self._current
        if cmd.command == "start" and cmd.task_id:
            self._started = time.monotonic()
            self._current = TaskStatus(
                stamp_ns=self._now_ns(),
                task_id=cmd.task_id,
                task=cmd.task,
                instruction=cmd.instruction,
                state="running",
                source="controller",
            )
        elif cmd.command == "stop" and cur is not None and cur.state == "running" and cmd.task_id in ("", cur.task_id):
            self._current = cur.model_copy(update={"state": "stopped", "reason": "stopped by command"})
        else:
            return
        self._publish()

    def _publish(self) -> None:
        cur = self._current
        if cur is not None:
            elapsed = time.monotonic() - self._started if cur.state == "running" else cur.elapsed_s
            self._current = cur = cur.model_copy(update={"stamp_ns": self._now_ns(), "elapsed_s": elapsed})
            self._pub.put(cur)

    def _republish(self) -> None:
        while not self._stop.wait(1.0):
            self._publish()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sub.undeclare()
        self._pub.close()
