"""The streaming inference service: observations from zenoh in, MotionChunks out (`compvla-policy serve`).

Threads (zenoh callbacks only store the newest message, never compute):

- zenoh callbacks: RobotState (…/robot/state), TaskCommand (…/task/command) and TaskStatus
  (…/task/status) are decoded and kept as "latest" with their local arrival time;
- camera worker: CameraFrames (…/camera/*) arrive through a `WorkerSubscriber` (a ring of
  the newest samples; decoding and JPEG decompression happen there, not in zenoh's thread);
- inference worker (`PolicyServer._infer_loop`): every `period_s` (default 0.1 s, the
  dataset's 10 Hz) it snapshots the newest state, frames and the active instruction, checks
  them, runs the backend, integrates the twists from the start pose
  (`shared.se3.integrate_body_twists`) and publishes the MotionChunk stamped with the
  RobotState's stamp (`obs_stamp_ns`; `start_pose` = that state's TCP pose for the models).
  When an inference takes longer than the period, the next one starts as soon as the chunk is
  published (back to back). A chunk covers T * dt = 2.5 s, so the next one is ready long
  before the current one runs out while the latency stays under the horizon;
- main thread: TaskStatus (source "policy") on change and at 1 Hz, ServiceHealth detail
  (latency p50/p99, observation age, refusals), a log line every 10 s.

Refusals (no chunk is published, the reason goes into TaskStatus.reason and the health detail):
no RobotState yet, a stale one (older than `max_age_s`, default 0.5 s), a required camera
missing or stale, no instruction for a model that needs one, no (or stale) SceneObjects
(…/scene/objects) for a task the backend `needs_scene` for ("no scene objects yet"), an unsupported
task, an inference error or an invalid chunk. Observation age is measured against `clock`: `wall`
(time.time_ns(); hosts synchronised by NTP/PTP) or `robot` (the robot's clock advanced by
the local time since its latest RobotState arrived: for a simulator stamping sim time, like
ROS's use_sim_time; a state stream that stops is then stale by its arrival time).

Backends (`load_backend`, the one parser of a policy spec, `compvla eval`'s too): `scripted`
(services/policy/scripted.py, no torch), `compvla:DIR` (services/policy/model_backend.py, a saved
CompVLAPolicy with its processors), `pi0:DIR` (the pi0 baseline of the same backbone, executed by
stiff position control), `replay:DATASET` (services/policy/replay.py, a converted demonstration
replayed). torch is imported only for model specs. Each is a `shared.episode.PolicyBackend`: its
`infer` returns a `PlannedChunk`, which `shared.episode.to_motion_chunk` turns into the MotionChunk.
An ablation (`--ablation`, services/policy/ablations.py: no_virtual, fixed_k, position) rewrites
every inference's k and d before the chunk is built. The start handshake (an episode runs from the
scene's acknowledgement on, on states stamped after it) is `shared.episode.EpisodeStart`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.episode import (
    Acknowledgements,
    EpisodeStart,
    Observation,
    PlannedChunk,
    PolicyBackend,
    to_motion_chunk,
)
from shared.messages import (
    CHUNK_DT_S,
    TASK_ACK_TIMEOUT_S,
    CameraFrame,
    MotionChunk,
    RobotState,
    SceneObjects,
    TaskCommand,
    TaskStatus,
)
from shared.pubsub import MessagePublisher, WorkerSubscriber, subscribe, undeclare
from shared.service import ServiceRuntime

from . import ablations

log = logging.getLogger("compvla.policy")
STATS_WINDOW = 200  # inferences kept for the latency / age percentiles
RETRY_S = 0.05  # after a refusal, look again this soon
CLOCKS = ("wall", "robot")


# --- the backends ---------------------------------------------------------------------------

__all__ = ["Observation", "PolicyBackend", "PolicyServer", "load_backend", "parse_spec", "serve"]
POLICY_KINDS = ("scripted", "replay", "compvla", "pi0")


def parse_spec(spec: str) -> tuple[str, str]:
    """(kind, directory) of a policy spec, or a ValueError saying what is wrong with it."""
    kind, sep, path = spec.partition(":")
    if kind not in POLICY_KINDS or (kind == "scripted") == bool(sep):
        raise ValueError(
            f"unknown policy spec {spec!r}: use scripted, replay:DATASET_DIR, compvla:CHECKPOINT_DIR "
            "or pi0:CHECKPOINT_DIR"
        )
    if kind != "scripted":
        if not path:
            raise ValueError(f"policy spec {spec!r}: give the directory, {kind}:DIR")
        if not Path(path).is_dir():
            what = "dataset" if kind == "replay" else "checkpoint"
            raise ValueError(f"policy {spec}: no such {what} directory {path!r}")
    return kind, path


def load_backend(spec: str, device: str | None = None, anchor: str = "measured") -> PolicyBackend:
    """`scripted`, `replay:DATASET`, `compvla:DIR` or `pi0:DIR` (the pi0 baseline, model_backend.py);
    a ValueError for a bad spec or directory, an ImportError for a model spec without torch.
    `anchor`: where a model's chunks start (shared.episode.ReferenceAnchor)."""
    kind, path = parse_spec(spec)
    if kind == "scripted":
        from .scripted import ScriptedBackend

        return ScriptedBackend()
    if kind == "replay":
        from .replay import ReplayBackend

        return ReplayBackend(path)
    from .model_backend import load_model_backend

    return load_model_backend(kind, path, device, anchor)


# --- the newest observations -----------------------------------------------------------------


def _decode_image(frame: CameraFrame) -> np.ndarray:
    if frame.encoding == "rgb8":
        return frame.data
    import io

    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(frame.data.tobytes())).convert("RGB"))
    if img.shape != (frame.height, frame.width, 3):
        raise ValueError(
            f"camera {frame.name!r}: jpeg decodes to {img.shape}, header says {frame.height}x{frame.width}"
        )
    return img


def _percentiles(values) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    arr = np.asarray(values, dtype=float)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


@dataclass
class Episode:
    task_id: str
    task: str
    instruction: str
    # A task started by a TaskCommand runs only once the scene's owner (sim or controller) has
    # acknowledged it by reporting it running: before that its start may never have reached a
    # controller (one restarting), and states from before the reset would plan from where the
    # last episode ended. Unacknowledged after TASK_ACK_TIMEOUT_S, the episode fails. States and
    # scene objects stamped before the acknowledgement (sim clock, the RobotState's) come from
    # before the reset, whatever order they arrive in (the acknowledgement can overtake the
    # start, and the start the last pre-reset state): `EpisodeStart.fresh`. Without a task id
    # (--task on the command line) it runs at once, from any state.
    start: EpisodeStart = field(default_factory=lambda: EpisodeStart("", 0))
    started: float = field(default_factory=time.monotonic)


@dataclass
class Status:
    state: str = "idle"
    reason: str = "waiting for a task (TaskCommand start, or --task / --instruction)"
    task_id: str = ""
    task: str = ""
    instruction: str = ""
    refused: int = 0
    chunks: int = 0
    latencies_s: deque = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))
    ages_s: deque = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))


class PolicyServer:
    def __init__(
        self,
        backend: PolicyBackend,
        rt: ServiceRuntime,
        *,
        max_age_s: float = 0.5,
        period_s: float = CHUNK_DT_S,
        clock: str = "wall",
        task: str = "",
        instruction: str = "",
        ablation: str = "none",
        ack_timeout_s: float = TASK_ACK_TIMEOUT_S,
    ) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.ablation = ablations.check(ablation)
        if max_age_s <= 0 or period_s < 0:
            raise ValueError("max_age_s must be > 0 and period_s >= 0")
        self.backend, self.rt, self.keys = backend, rt, rt.keys
        self.max_age_s, self.period_s, self.clock = max_age_s, period_s, clock
        self.ack_timeout_s = ack_timeout_s
        self.default_instruction = instruction
        self.lock = threading.Lock()
        self.status = Status()
        self.episode: Episode | None = None
        self._state: tuple[RobotState, float] | None = None  # (message, monotonic arrival)
        self._frames: dict[str, tuple[np.ndarray, int, float]] = {}  # name -> (image, stamp_ns, arrival)
        self._scene: SceneObjects | None = None  # newest …/scene/objects (only when the backend needs it)
        self._task_instructions: dict[str, str] = {}  # task -> instruction seen in others' TaskStatus
        self._seq = 0
        # task id -> stamp of the first `running` the scene reported for it, newest 16
        self._acked = Acknowledgements(keep=16)
        self._last_logged_reason = None
        s = rt.session
        self.chunk_pub = MessagePublisher(s, self.keys.policy_chunk, first_put_wait_s=1.0, stop_event=rt.stop_event)
        self.status_pub = MessagePublisher(s, self.keys.task_status, first_put_wait_s=0)
        self._subs = [
            subscribe(s, self.keys.robot_state, RobotState, self._on_state),
            subscribe(s, self.keys.task_command, TaskCommand, self._on_command),
            subscribe(s, self.keys.task_status, TaskStatus, self._on_task_status),
            # kept for the tasks the backend `needs_scene` for (which the next start may name)
            subscribe(s, self.keys.scene_objects, SceneObjects, self._on_scene),
        ]
        self._camera_sub = (
            WorkerSubscriber(s, self.keys.cameras, CameraFrame, self._on_frame, capacity=4 * len(backend.cameras))
            if backend.cameras
            else None
        )
        if task or instruction:
            self.start_episode(Episode("", task, instruction))

    # -- zenoh callbacks: tiny ------------------------------------------------------------------
    def _on_state(self, msg: RobotState, _sample) -> None:
        self._state = (msg, time.monotonic())

    def _on_scene(self, msg: SceneObjects, _sample) -> None:
        self._scene = msg

    def _on_frame(self, frame: CameraFrame, _sample) -> None:
        if frame.name in self.backend.cameras:
            self._frames[frame.name] = (_decode_image(frame), frame.stamp_ns, time.monotonic())

    def _on_command(self, cmd: TaskCommand, _sample) -> None:
        if cmd.command == "start":
            start = EpisodeStart.begin(cmd.task_id, self._acked)
            self.start_episode(Episode(cmd.task_id, cmd.task, cmd.instruction, start=start))
        elif cmd.command == "stop" and cmd.task_id and (ep := self.episode) is not None and ep.task_id != cmd.task_id:
            return  # a stop for another (an earlier, failed) task: the running episode goes on
        else:
            self.end_episode("stopped" if cmd.command == "stop" else "idle", f"task command {cmd.command}")

    def _on_task_status(self, st: TaskStatus, _sample) -> None:
        if st.source == "policy":
            return
        if st.task and st.instruction:
            self._task_instructions[st.task] = st.instruction
        ep = self.episode
        self._acked.note(st)  # an acknowledgement may overtake its start (another key)
        if ep is not None and st.task_id == ep.task_id and st.state == "running" and ep.start.acknowledge(self._acked):
            self._state = self._scene = None  # only states (and scenes) from after the reset from now on
        if ep is not None and st.state in ("succeeded", "failed", "stopped") and st.task in ("", ep.task):
            if not ep.task_id or st.task_id in ("", ep.task_id):
                self.end_episode("idle", f"episode ended: {st.state} ({st.source or 'task'})")

    # -- episodes -------------------------------------------------------------------------------
    def start_episode(self, ep: Episode) -> None:
        reason = self.backend.check_task(ep.task) if ep.task or not self.backend.needs_instruction else None
        with self.lock:
            if reason:
                self.episode = None
                self._set_status("failed", reason, ep)
                log.warning("task refused", extra={"task": ep.task, "reason": reason})
                return
            self.backend.start_episode(ep.task, ep.instruction)
            self.episode = ep
            # Always published: it is the policy's acknowledgement of this task id.
            waiting = "" if ep.start.acknowledged else f"waiting for the scene to start task {ep.task_id}"
            self._set_status("running", waiting, ep, force=True)
        log.info("episode", extra={"task": ep.task, "task_id": ep.task_id, "instruction": ep.instruction})

    def end_episode(self, state: str, reason: str, ep: Episode | None = None) -> None:
        """With `ep` (only if it is still the current one), the status names its task id."""
        with self.lock:
            if self.episode is None and self.status.state != "running":
                return
            if ep is not None and self.episode is not ep:
                return
            self.episode = None
            self._set_status(state, reason, ep)
        log.info("episode over", extra={"reason": reason})

    def _set_status(self, state: str, reason: str, ep: Episode | None, force: bool = False) -> None:
        st = self.status
        changed = force or (st.state, st.reason) != (state, reason)
        st.state, st.reason = state, reason
        if ep is not None or state != "running":
            # A status after the episode ended carries no task_id: it must not overwrite the
            # outcome others reported for that episode.
            st.task_id = ep.task_id if ep is not None and state != "idle" else ""
            st.task = ep.task if ep is not None else ""
            st.instruction = ep.instruction if ep is not None else ""
        if changed:
            self._publish_status()

    def _publish_status(self) -> None:
        st = self.status
        self.status_pub.put(
            TaskStatus(
                stamp_ns=time.time_ns(),
                task_id=st.task_id,
                task=st.task,
                instruction=st.instruction[:4000],
                state=st.state,
                reason=st.reason[:4000],
                source="policy",
            )
        )

    # -- observations ---------------------------------------------------------------------------
    def _now_ns(self, state: tuple[RobotState, float] | None) -> int:
        if self.clock == "wall" or state is None:
            return time.time_ns()
        msg, arrival = state
        return msg.stamp_ns + int((time.monotonic() - arrival) * 1e9)

    def snapshot(self, ep: Episode) -> tuple[Observation | None, str]:
        """The newest complete, fresh observation, or None and the reason it is refused."""
        state = self._state
        if state is None:
            return None, f"incomplete observation: no RobotState received on {self.keys.robot_state}"
        msg, arrival = state
        if not ep.start.fresh(msg):
            return None, f"incomplete observation: no RobotState yet from after the scene's reset for task {ep.task_id}"
        now_ns = self._now_ns(state)
        since_arrival = time.monotonic() - arrival
        age = max((now_ns - msg.stamp_ns) / 1e9, since_arrival if self.clock == "robot" else 0.0)
        limit = f"limit {self.max_age_s:.2f} s"
        if age > self.max_age_s:
            return None, f"stale observation: RobotState is {age:.2f} s old ({limit}, clock {self.clock})"
        if age < -self.max_age_s:
            return None, (
                f"RobotState stamp is {-age:.2f} s in the future: clocks not synchronised "
                "(use --clock robot for a simulator's clock)"
            )
        images = {}
        for cam in self.backend.cameras:
            frame = self._frames.get(cam)
            if frame is None:
                need = ", ".join(self.backend.cameras)
                return None, f"incomplete observation: no frame from camera {cam!r} on {self.keys.camera(cam)} " + (
                    f"(the policy needs {need})"
                )
            img, stamp, _ = frame
            cam_age = (now_ns - stamp) / 1e9
            if cam_age > self.max_age_s:
                return None, f"stale observation: camera {cam!r} frame is {cam_age:.2f} s old ({limit})"
            images[cam] = img
        instruction = ep.instruction or self.default_instruction or self._task_instructions.get(ep.task, "")
        if self.backend.needs_instruction and not instruction:
            return None, f"no instruction for task {ep.task!r}: give one in the TaskCommand or --instruction"
        scene = self._scene
        if self.backend.needs_scene(ep.task):
            if scene is None:
                return None, f"incomplete observation: no scene objects yet on {self.keys.scene_objects}"
            if not ep.start.fresh(scene):
                return None, f"incomplete observation: no scene objects yet from after the reset for task {ep.task_id}"
            scene_age = (now_ns - scene.stamp_ns) / 1e9
            if scene_age > self.max_age_s:
                return None, f"stale observation: scene objects are {scene_age:.2f} s old ({limit})"
        return Observation(msg, images, instruction, ep.task, age, scene), ""

    # -- inference ------------------------------------------------------------------------------
    def build_chunk(self, plan: PlannedChunk, obs: Observation, ep: Episode) -> MotionChunk:
        self._seq += 1
        return to_motion_chunk(
            plan,
            seq=self._seq - 1,
            stamp_ns=self._now_ns(self._state),
            obs_stamp_ns=obs.state.stamp_ns,
            task_id=ep.task_id,
            policy=self.backend.policy_name(),
        )

    def step(self) -> bool:
        """One cycle: snapshot, check, infer, publish. True when a chunk went out."""
        ep = self.episode
        if ep is None:
            return False
        if not ep.start.acknowledged and time.monotonic() - ep.started > self.ack_timeout_s:
            reason = f"not acknowledged: no controller started task {ep.task_id} within {self.ack_timeout_s:g} s"
            log.warning("task not acknowledged", extra={"task_id": ep.task_id})
            self.end_episode("failed", reason, ep)
            return False
        waiting = f"waiting for the scene to start task {ep.task_id}"
        obs, reason = self.snapshot(ep) if ep.start.acknowledged else (None, waiting)
        if obs is not None:
            t0 = time.perf_counter()
            try:
                plan = ablations.apply(self.ablation, self.backend.infer(obs))
                chunk = self.build_chunk(plan, obs, ep)
            except Exception as exc:  # a model error must not take the service down
                log.exception("inference failed")
                reason = f"inference failed: {type(exc).__name__}: {str(exc)[:300]}"
            else:
                latency = time.perf_counter() - t0
                if self.episode is not ep:  # stopped while inferring
                    return False
                self.chunk_pub.put(chunk)
                with self.lock:
                    st = self.status
                    st.chunks += 1
                    st.latencies_s.append(latency)
                    st.ages_s.append(obs.age_s)
                    if st.state == "running" and st.reason:
                        self._set_status("running", "", ep)
                return True
        with self.lock:
            self.status.refused += 1
            if self.episode is ep:
                self._set_status("running", f"refused: {reason}", ep)
        if reason != self._last_logged_reason:
            self._last_logged_reason = reason
            log.warning("observation refused", extra={"reason": reason})
        return False

    def _infer_loop(self) -> None:
        stop = self.rt.stop_event
        next_t = time.monotonic()
        while not stop.is_set():
            delay = next_t - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            start = time.monotonic()
            published = self.step()
            # Fixed period; back to back when an inference overran it; soon again after a refusal.
            next_t = start + self.period_s if published else time.monotonic() + RETRY_S
            if published:
                self._last_logged_reason = None

    # -- health and the main loop ---------------------------------------------------------------
    def health_detail(self) -> dict[str, Any]:
        st = self.status
        with self.lock:
            lat = _percentiles(st.latencies_s)
            ages = _percentiles(st.ages_s)
            last_age = st.ages_s[-1] if st.ages_s else 0.0
        state = self._state
        obs_age = ""
        if state is not None:
            obs_age = round((self._now_ns(state) - state[0].stamp_ns) / 1e6, 1)
        return {
            "policy": self.backend.name,
            "device": self.backend.device,
            "task": st.task,
            "task_state": st.state,
            "reason": st.reason,
            "chunks": st.chunks,
            "refused": st.refused,
            "latency_p50_ms": round(lat[0] * 1e3, 2),
            "latency_p99_ms": round(lat[1] * 1e3, 2),
            "obs_age_ms": obs_age,  # of the newest RobotState, now
            "obs_age_used_ms": round(last_age * 1e3, 1),  # of the state behind the last chunk
            "obs_age_p50_ms": round(ages[0] * 1e3, 1),
            "obs_age_p99_ms": round(ages[1] * 1e3, 1),
            "max_obs_age_s": self.max_age_s,
            "period_s": self.period_s,
            "clock": self.clock,
            "ablation": self.ablation,
        }

    def update_health(self, warmup_ms: float) -> dict[str, Any]:
        detail = self.health_detail()
        refusing = bool(detail["reason"]) and detail["task_state"] in ("running", "failed")
        self.rt.set_health("degraded" if refusing else "ok", phase="serving", warmup_ms=round(warmup_ms, 1), **detail)
        return detail

    def run(self, warmup_ms: float = 0.0) -> None:
        self.update_health(warmup_ms)
        worker = threading.Thread(target=self._infer_loop, name="policy-infer", daemon=True)
        worker.start()
        next_status = next_log = time.monotonic()
        try:
            while not self.rt.stop_event.wait(0.1):
                detail = self.update_health(warmup_ms)
                now = time.monotonic()
                if now >= next_status:
                    next_status = now + 1.0
                    with self.lock:
                        self._publish_status()
                if now >= next_log:
                    next_log = now + 10.0
                    keys = ("task_state", "chunks", "refused", "latency_p50_ms", "latency_p99_ms", "obs_age_ms")
                    log.info("serving", extra={k: detail[k] for k in keys})
        finally:
            self.rt.stop_event.set()
            worker.join(10.0)

    def close(self) -> None:
        undeclare(self._subs, self._camera_sub, self.chunk_pub, self.status_pub)


def serve(spec: str, rt: ServiceRuntime, *, device: str | None = None, **options: Any) -> None:
    """Load the backend, warm it up, then serve until the runtime stops. `options` are the
    PolicyServer's (max_age_s, period_s, clock, task, instruction, ablation: services/policy/ablations.py)."""
    ablations.check(options.get("ablation", "none"))
    rt.set_health("starting", policy=spec, phase="loading")
    backend = load_backend(spec, device)
    rt.set_health("starting", policy=backend.name, device=backend.device, phase="warmup")
    t0 = time.perf_counter()
    backend.warmup()
    warmup_ms = (time.perf_counter() - t0) * 1e3
    log.info("ready", extra={"policy": backend.name, "device": backend.device, "warmup_ms": round(warmup_ms, 1)})
    server = PolicyServer(backend, rt, **options)
    try:
        server.run(warmup_ms)
    finally:
        server.close()
