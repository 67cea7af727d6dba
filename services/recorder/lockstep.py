"""`compvla-recorder demos` in lockstep: follower, sim, operator and recorder in one process, on sim time.

The realtime path (demos.py) runs the follower as `compvla-controller --backend sim-inproc
--teleop` and records it over zenoh at the pace of the wall clock. Here the same pieces run in
one process, stepped tick by tick, as fast as the CPU allows:

- The follower is the controller service itself (`ControllerService`: `EdgeController` in teleop
  mode in a `ControlLoop` with clock "lockstep" over `SimInprocBackend`), with its own telemetry:
  RobotState and the raw F/T reading at 100 Hz, ControllerStatus and SceneObjects at 10 Hz,
  TaskStatus on change and at 1 Hz, camera frames at `camera_hz`. Frames are rendered on the
  loop's thread at the step they are due (the service renders a snapshot of that step in a
  thread, which a loop faster than real time would outrun).
- `LocalBus` stands in for the zenoh session: a message put on a key is encoded as on the wire,
  written to the open episode with the sim clock as its log time, and handed to that key's
  subscribers within the same call. The follower and the operator subscribe through
  `shared.pubsub` as they do over zenoh.
- The operator (operators.py) sees the newest RobotState and SceneObjects and answers at 200 Hz
  of sim time with the realtime path's episode logic (`demos.TARGET_HZ`, `demos._Ending`); its
  target reaches the follower at the next tick, 1 ms later, about what loopback zenoh takes.
  Neither path models more latency than that.

Each episode is one MCAP file with the topics, encodings and metadata of a zenoh recording of
the realtime path (plus `clock: lockstep`), so `compvla-recorder convert` reads both alike. Log
times are on the sim clock (`SimEnv.stamp_ns`), the realtime recording's on the wall clock: each
is the clock its streams were stamped on.

This is the one place the recorder runs another service's code (docs/architecture.md), imported
lazily: the recorder still imports without mujoco.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from pathlib import Path

import numpy as np

from shared.keys import Keys
from shared.messages import TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher

from .capture import EpisodeWriter, episode_name, outcome_metadata, start_metadata
from .demos import TARGET_HZ, DemoResult, _Ending, _Latest, task_id_of, teleop_target
from .operators import OPERATORS, make_operator

log = logging.getLogger("compvla.recorder.lockstep")
TAIL_TICKS = 300  # the realtime path waits 0.3 s after the operator's last target, recorded too
TASK_STATUS_EVERY = 1000  # ticks: the follower's 1 Hz task status, on sim time


class _Payload(bytes):
    """A payload as zenoh's sample hands it over (`len`, `to_bytes`)."""

    def to_bytes(self) -> bytes:
        return bytes(self)


class _Sample:
    __slots__ = ("key_expr", "payload")

    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(payload)


class _Matching:
    matching = True  # everything put on the bus reaches the recording


class _Declared:
    def __init__(self, bus: LocalBus, key: str, callback=None) -> None:
        self.bus, self.key, self.callback = bus, key, callback
        self.matching_status = _Matching()

    def put(self, payload: bytes) -> None:
        self.bus.put(self.key, payload)

    def undeclare(self) -> None:
        if self.callback is not None:
            self.bus.subscribers[self.key].remove(self)


class LocalBus:
    """The part of a zenoh session that `shared.pubsub` uses, within one thread of one process.

    `put` hands the payload to `record(key, payload)` first (the recorder's arrival), then to the
    subscribers of exactly that key, in the caller's thread: no queue, no loss, no reordering."""

    def __init__(self, record) -> None:
        self.record = record
        self.subscribers: dict[str, list[_Declared]] = collections.defaultdict(list)

    def declare_publisher(self, key: str, **_options) -> _Declared:
        return _Declared(self, key)

    def declare_subscriber(self, key: str, callback) -> _Declared:
        sub = _Declared(self, key, callback)
        self.subscribers[key].append(sub)
        return sub

    def put(self, key: str, payload: bytes) -> None:
        self.record(key, payload)
        for sub in list(self.subscribers.get(key, ())):
            sub.callback(_Sample(key, payload))


class _Runtime:
    """What ControllerService takes from a ServiceRuntime."""

    def __init__(self, session: LocalBus, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.stop_event = threading.Event()

    def set_health(self, state: str, **detail) -> None:
        pass


class _InlineFrames:
    """The follower's camera frames, rendered on the loop's thread at the step they are due."""

    def __init__(self, env, publish) -> None:
        self.env, self.publish = env, publish

    def maybe_snapshot(self) -> None:
        for frame in self.env.frames_due():
            self.publish(frame)

    def start(self) -> None:
        pass

    def stop(self, timeout_s: float = 2.0) -> None:
        pass


class LockstepDemos:
    """Scripted demonstrations through the follower in this process, recorded to `out`.

    `cameras` as `SimEnv` names them, rendered at `camera_hz` (sim time) and `camera_size`
    (width, height). Bad input (task, camera, rate, size) raises ValueError before anything runs."""

    def __init__(
        self,
        task: str,
        out: Path,
        *,
        keys: Keys | None = None,
        cameras: tuple[str, ...] = (),
        camera_hz: float = 30.0,
        camera_size: tuple[int, int] = (224, 224),
        flush_s: float = 0.5,
    ) -> None:
        if task not in OPERATORS:
            known = ", ".join(sorted(OPERATORS))
            raise ValueError(f"no scripted operator for task {task!r} (scripted operators: {known})")
        if not (camera_hz > 0 and math.isfinite(camera_hz)):
            raise ValueError(f"the camera rate must be positive, got {camera_hz}")
        width, height = camera_size
        if not (16 <= width <= 2048 and 16 <= height <= 2048):
            raise ValueError(f"camera size {width}x{height}: width and height must be 16 to 2048 pixels")
        from services.controller.backends import SimInprocBackend
        from services.controller.service import ControllerService
        from services.controller.teleop import TeleopGains
        from services.sim.env import SimEnv
        from services.sim.model import SceneOptions

        self.task, self.out, self.flush_s = task, Path(out), flush_s
        self.keys = keys or Keys.for_robot()
        self.bus = LocalBus(self._record)
        self._writer: EpisodeWriter | None = None
        self._log_ns: int | None = None  # a log time that is not the sim clock's (the start command)
        self._next_flush = 0.0
        # The follower as `compvla-controller --backend sim-inproc --teleop` builds it (default
        # gains and limits), its scene reset by each episode's start command.
        self.env = SimEnv(
            task, 0, options=SceneOptions(width=int(width), height=int(height)), camera_hz=camera_hz, cameras=cameras
        )
        self.follower = ControllerService(
            SimInprocBackend(env=self.env), _Runtime(self.bus, self.keys), clock="lockstep", teleop=TeleopGains()
        )
        if self.follower.frames is not None:
            pubs = self.follower.camera_pubs
            self.follower.frames = _InlineFrames(self.env, lambda f: pubs[f.name].put(f))
        self.loop = self.follower.loop
        self.latest = _Latest()
        self._subs = self.latest.subscribe(self.bus, self.keys)
        self.commands = MessagePublisher(self.bus, self.keys.task_command, first_put_wait_s=0)
        self.targets = MessagePublisher(self.bus, self.keys.teleop_target, first_put_wait_s=0, express=True)
        self.seq = 0

    # -- the recording -----------------------------------------------------------------------
    def _record(self, key: str, payload: bytes) -> None:
        w = self._writer
        if w is None:
            return
        w.write(key, payload, self._log_ns if self._log_ns is not None else self.env.stamp_ns)
        if time.monotonic() >= self._next_flush:  # crash safety as the recorder's: at most flush_s lost
            w.flush()
            self._next_flush = time.monotonic() + self.flush_s

    def _begin(self, cmd: TaskCommand) -> None:
        name = episode_name(cmd.task_id, cmd.task)
        meta = {"name": name, "prefix": self.keys.prefix, **start_metadata(cmd), "clock": "lockstep"}
        self._writer = EpisodeWriter(self.out, name, meta)
        self._next_flush = time.monotonic() + self.flush_s

    def _finish(self, status: TaskStatus | None) -> Path:
        w, self._writer = self._writer, None
        return w.finish(outcome_metadata(status))

    # -- the follower ------------------------------------------------------------------------
    def _apply_commands(self) -> None:
        """Task commands take effect between ticks, before the next one reads the robot (the
        service applies them after a tick, whose state from before a reset the converter drops)."""
        pending = self.follower._task_commands
        while pending:
            self.follower._apply_task_command(pending.popleft())

    def _tick(self) -> None:
        if (self.loop.ticks + 1) % TASK_STATUS_EVERY == 0:
            self.follower._next_task_wall = 0.0  # its 1 Hz republication counts wall time
        self.loop.tick()

    # -- one episode -------------------------------------------------------------------------
    def run_episode(self, seed: int, max_s: float = 90.0) -> DemoResult:
        """One demonstration of scene seed `seed`, recorded into its own MCAP file; an exception
        (Ctrl-C included) leaves that file partial."""
        task_id = task_id_of(self.task, seed)
        wall0 = time.perf_counter()
        # The start is stamped on the wall clock, from which the reset's sim clock then starts:
        # the file's log times only go forward.
        cmd = TaskCommand(stamp_ns=time.time_ns(), command="start", task=self.task, task_id=task_id, seed=seed)
        self._begin(cmd)
        # What the operator saw of the last episode is gone: its stamps (sim time from the last
        # reset, ahead of the wall clock when faster than real time) can be later than this reset's.
        self.latest.clear()
        start = self.latest.begin(task_id)  # the realtime path's handshake (shared.episode)
        try:
            self._log_ns = cmd.stamp_ns
            self.commands.put(cmd)
            self._log_ns = None
            self._apply_commands()
            st = self.latest.status
            if not start.acknowledge(self.latest.acks):  # the bus delivers at once: now or never
                reason = st.reason if st is not None and st.task_id == task_id else "the follower did not start it"
                self._finish(st)
                return DemoResult(seed, "failed", 0.0, reason, 0.0, wall_s=time.perf_counter() - wall0)
            # The bus delivers in order: everything from here on is of the new scene.
            while not start.ready(self.latest.state, self.latest.scene):
                self._tick()
                if self.env.time_s > 20.0:
                    raise RuntimeError(f"no robot state and scene of episode {task_id} from the follower")
            first = self.latest.state
            operator = make_operator(self.task, first, np.random.default_rng(seed), self.latest.scene)
            every = max(1, int(round(1.0 / (TARGET_HZ * self.loop.period_ns * 1e-9))))
            ending = _Ending(task_id)
            while True:
                state = self.latest.state
                # The operator's clock is the robot's, as in the realtime path: the newest state's stamp.
                t = (state.stamp_ns - first.stamp_ns) * 1e-9
                if ending.over(self.latest.status, t):
                    break
                T = operator.target(t, state, self.latest.scene)
                if T is None or t > max_s:
                    break
                self.seq += 1
                self.targets.put(teleop_target(self.env.stamp_ns, self.seq, self.task, T, operator.gripper))
                for _ in range(every):
                    self._tick()
            for _ in range(TAIL_TICKS):
                self._tick()
            st = self.latest.status
            state, metric, reason = self.latest.outcome(task_id)  # before the stop changes it
            # The recorder ends the episode on the stop command, before it would record it.
            self._finish(st)
            self.commands.put(TaskCommand(stamp_ns=self.env.stamp_ns, command="stop", task_id=task_id))
            self._apply_commands()
        except BaseException:
            if self._writer is not None:  # left partial: the next run records this seed again
                self._writer.abort()
                self._writer = None
            raise
        return DemoResult(
            seed,
            state,
            metric,
            reason,
            time.perf_counter() - wall0,
            sim_s=self.env.time_s,
            wall_s=time.perf_counter() - wall0,
        )

    def close(self) -> None:
        if self._writer is not None:
            self._writer.abort()
            self._writer = None
        for sub in self._subs:
            sub.undeclare()
        self.follower.close()
