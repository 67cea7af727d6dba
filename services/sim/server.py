"""The sim as a zenoh service.

Published: RobotState on `…/robot/state` (default 100 Hz of sim time) and, in realtime while a
subscriber matches (the controller's `sim` backend), on `…/sim/state` after every 1 ms step; CameraFrame on
`…/camera/<name>` (default 10 Hz), TaskStatus on `…/task/status` (on change and at 1 Hz).
Subscribed: JointTorqueCommand on `…/sim/command`. Queries: `…/sim/step` (lockstep exchange:
a JointTorqueCommand in, the RobotState after its steps out), `…/sim/reset` (a TaskCommand
with task and seed in, TaskStatus out), `…/sim/status`.

Clocks: `lockstep` advances physics only per command (deterministic, as fast as the caller);
`realtime` steps at 1 kHz paced to wall time, holding the last torque command (zero-order
hold), like a real robot; its camera frames render in their own thread from a snapshot so
that rendering never stalls the physics.
"""

from __future__ import annotations

import logging
import queue
import time

import numpy as np
import zenoh

from services.sim.env import SimEnv
from services.sim.frames import FrameRenderer
from shared.codec import CodecError, decode, encode
from shared.messages import JointTorqueCommand, TaskCommand
from shared.pubsub import MessagePublisher, OnChange, subscribe, task_summary, undeclare
from shared.service import ServiceRuntime

log = logging.getLogger("compvla.sim")
MAX_CATCH_UP_STEPS = 20  # realtime: beyond this the sim drops time instead of racing to catch up
SCENE_EVERY = 100  # steps: the scene objects at 10 Hz


class SimServer:
    def __init__(self, env: SimEnv, rt: ServiceRuntime, clock: str = "lockstep", state_hz: float = 100.0) -> None:
        if clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {clock!r}")
        self.env, self.rt, self.clock = env, rt, clock
        self.keys = rt.keys
        self.work: queue.Queue = queue.Queue()
        s = rt.session
        self.state_pub = MessagePublisher(s, self.keys.robot_state, first_put_wait_s=0, express=True)
        self.status_pub = MessagePublisher(s, self.keys.task_status, first_put_wait_s=0)
        self.scene_pub = MessagePublisher(s, self.keys.scene_objects, first_put_wait_s=0)
        self.camera_pubs = {c: MessagePublisher(s, self.keys.camera(c), first_put_wait_s=0) for c in env.cameras}
        self.state_every = max(1, int(round(1.0 / (state_hz * env.model.opt.timestep))))
        # Per-step state for a controller closing the loop in realtime (checked for a match every 100 steps).
        self.step_state_pub = MessagePublisher(s, self.keys.sim("state"), first_put_wait_s=0, express=True)
        self._step_state_matched = False
        self._pending: tuple[np.ndarray, float | None] | None = None
        self._status_news = OnChange(self.status_pub, task_summary)
        self.overruns = 0
        self.commands = 0
        self.bad_commands = 0  # payloads on …/sim/command that did not decode (NaN, wrong shape, garbage)
        self._sub = subscribe(
            s, self.keys.sim("command"), JointTorqueCommand, self._on_command, on_error=self._on_bad_command
        )
        # Episodes: a task command starts (resets) or stops the scene, as the reset query does.
        self._task_sub = subscribe(s, self.keys.task_command, TaskCommand, self._on_task_command)
        self._queryables = [
            s.declare_queryable(self.keys.sim("step"), self._on_step_query),
            s.declare_queryable(self.keys.sim("reset"), self._on_reset_query),
            s.declare_queryable(self.keys.sim("status"), self._on_status_query),
        ]
        self.frames = FrameRenderer(env, lambda f: self.camera_pubs[f.name].put(f))

    # --- inputs: zenoh callbacks stay tiny and hand work to the physics thread -------------
    # (one thread owns the env: MuJoCo's GL contexts are bound to the thread that made them)
    def _on_command(self, cmd: JointTorqueCommand, _sample: zenoh.Sample) -> None:
        self.commands += 1
        if self.clock == "realtime":
            self._pending = (cmd.tau, cmd.gripper)  # picked up by the next 1 ms step
        else:
            self.work.put(("command", cmd, None))

    def _on_step_query(self, query: zenoh.Query) -> None:
        if self.clock != "lockstep":
            return query.reply_err(b"sim/step needs --clock lockstep")
        try:
            cmd = decode(query.payload.to_bytes() if query.payload else b"", JointTorqueCommand)
        except CodecError as exc:
            return query.reply_err(str(exc).encode())
        self.work.put(("step", cmd, query))

    def _on_reset_query(self, query: zenoh.Query) -> None:
        try:
            cmd = decode(query.payload.to_bytes(), TaskCommand) if query.payload else None
        except CodecError as exc:
            return query.reply_err(str(exc).encode())
        self.work.put(("reset", cmd, query))

    def _on_task_command(self, cmd: TaskCommand, _sample: zenoh.Sample) -> None:
        self.work.put(("reset" if cmd.command in ("start", "reset") else "stop", cmd, None))

    def _on_status_query(self, query: zenoh.Query) -> None:
        self.work.put(("status", None, query))

    def _do(self, kind: str, cmd, query: zenoh.Query | None) -> None:
        """Runs on the physics thread."""
        if kind == "command":
            self._advance(cmd)
        elif kind == "step":
            self._advance(cmd)
            query.reply(query.key_expr, encode(self.env.state()))
        elif kind == "status":
            query.reply(query.key_expr, encode(self.env.status()))
        elif kind == "stop":
            outcome = self.env.task.outcome
            # A stop names its task (or none): a late stop for an earlier task leaves this one be.
            if outcome.state == "running" and (cmd is None or cmd.task_id in ("", self.env.task_id)):
                outcome.state, outcome.reason = "stopped", "stopped by command"
            self._publish_status(force=True)
        elif kind == "reset":
            try:
                self.env.reset(
                    (cmd.task or None) if cmd else None, cmd.seed if cmd else None, task_id=cmd.task_id if cmd else ""
                )
            except ValueError as exc:
                if query is not None:
                    query.reply_err(str(exc).encode())
                else:
                    log.warning("task command refused", extra={"error": str(exc)})
                return
            if cmd is not None and cmd.instruction:
                self.env.task.instruction = cmd.instruction
            status = self.env.status()
            log.info("reset", extra={"task": status.task, "seed": self.env.seed, "task_id": status.task_id})
            self.rt.set_health("ok", task=status.task, seed=self.env.seed, tasks=self._tasks)
            if query is not None:
                query.reply(query.key_expr, encode(status))
            self._publish_status(force=True)

    def _drain(self, timeout_s: float | None) -> None:
        try:
            item = self.work.get(timeout=timeout_s) if timeout_s else self.work.get_nowait()
        except queue.Empty:
            return
        while True:
            try:
                self._do(*item)
            except Exception:  # a bad request must not stop the sim
                log.exception("request failed", extra={"kind": item[0]})
            try:
                item = self.work.get_nowait()
            except queue.Empty:
                return

    # --- stepping -------------------------------------------------------------------------
    def _advance(self, cmd: JointTorqueCommand) -> None:
        for i in range(cmd.steps):
            self.env.step(cmd.tau if i == 0 else None, cmd.gripper if i == 0 else None)
            self._after_step(render_inline=True)

    def _after_step(self, render_inline: bool) -> None:
        env = self.env
        if env.steps % self.state_every == 0:
            self.state_pub.put(env.state())
        if env.steps % SCENE_EVERY == 0:
            self.scene_pub.put(env.scene())
        if self.clock == "realtime":
            if env.steps % 100 == 0:
                self._step_state_matched = self.step_state_pub.matched
            if self._step_state_matched:
                self.step_state_pub.put(env.state())
        if render_inline:
            for frame in env.frames_due():
                self.camera_pubs[frame.name].put(frame)
        else:
            self.frames.maybe_snapshot()
        self._publish_status()

    def _on_bad_command(self, exc: Exception) -> None:
        self.bad_commands += 1
        if self.bad_commands == 1 or self.bad_commands % 100 == 0:
            log.warning("refused torque command", extra={"error": str(exc), "refused": self.bad_commands})

    def _publish_status(self, force: bool = False) -> None:
        if self._status_news.put(self.env.status(), force):
            log_ = self.env.robot.log  # the torque interface's own refusals and clips
            self.rt.set_health(
                "ok",
                tasks=self._tasks,
                refused_commands=self.bad_commands + log_.rejected,
                clipped_commands=log_.clipped,
                command_faults=",".join(log_.faults),
                safety_stop=self.env.robot.reflex or "",
            )

    @property
    def _tasks(self) -> str:
        """The tasks this scene offers (in its health: the gateway refuses others with the list)."""
        return ",".join(self.env.task_names())

    def run(self) -> None:
        """Serve until the runtime is asked to stop."""
        log.info("serving", extra={"clock": self.clock, "task": self.env.task.name, "seed": self.env.seed})
        self.rt.set_health("ok", task=self.env.task.name, clock=self.clock, tasks=self._tasks)
        self._publish_status(force=True)
        self.state_pub.put(self.env.state())
        if self.clock == "lockstep":
            while not self.rt.stop_event.is_set():
                self._drain(timeout_s=0.2)
                self._publish_status()
            return
        self.frames.start()
        dt = self.env.model.opt.timestep
        next_t = time.monotonic()
        while not self.rt.stop_event.is_set():
            now = time.monotonic()
            if now < next_t:
                time.sleep(next_t - now)
                continue
            behind = int((now - next_t) / dt)
            if behind > MAX_CATCH_UP_STEPS:
                self.overruns += behind
                next_t = now  # drop the lost time rather than run faster than real time
            if not self.work.empty():
                self._drain(timeout_s=None)
            pending, self._pending = self._pending, None
            if pending is not None:
                self.env.step(*pending)
            else:
                self.env.step()
            self._after_step(render_inline=False)
            next_t += dt
        self.frames.stop()

    def close(self) -> None:
        undeclare(self._queryables, self.step_state_pub, self._sub, self._task_sub)
        self.env.close()
