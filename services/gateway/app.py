"""The REST side of the gateway: a task instruction in, an episode started over zenoh.

    GET  /                         the operator's console (static HTML and a small script)
    POST /v1/tasks                 {"instruction", "task", "robot", "max_duration_s", "seed"} -> 202 {"task_id", ...}
    GET  /v1/tasks                 the tasks this gateway started
    GET  /v1/tasks/{task_id}       state, timing and metrics (success, erased fraction, peak force, reason)
    POST /v1/tasks/{task_id}/stop
    GET  /v1/health                the live services (liveliness tokens + health answers)
    GET  /v1/robots                the robots served, with their live services and the tasks their scene offers
    GET  /v1/robots/{robot}/state  the latest RobotState of a robot
    GET  /v1/robots/{robot}/telemetry          contact force, stiffness and displacement asked for, mode
    GET  /v1/robots/{robot}/cameras/{name}.png the latest frame of a camera

Every /v1 route needs `Authorization: Bearer <token>` when the gateway has a token (401
otherwise); the console at / is public and asks for the token. One task at a time per robot:
a second start while one runs answers 409.

A task's life: the start is refused at once (4xx/503, a message saying why) for a malformed
body, a robot that is neither configured nor has a live controller (404 with the robots
served), a robot whose controller or policy is not alive (503), a task its scene does not
offer (422 with the list the controller declares in its health), a busy robot (409) or too
many POSTs for one token (429). Otherwise a TaskCommand `start` goes out on
`compvla/<robot>/task/command` and the task is `pending` until the scene's owner (the
controller's in-process sim, or the sim service) reports it running: that TaskStatus is the
acknowledgement, and the policy's own status for the task id is its acknowledgement. A task
that either does not acknowledge within `ack_timeout_s` fails with that reason (and a stop is
sent, so that a late start is undone); a service of the task that goes away (liveliness) fails
it; one that outlives its `max_duration_s` is stopped. The gateway imports no service and no
GPU stack: it speaks only the contracts in `shared/`.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import threading
import time
import uuid
import zlib
from collections import OrderedDict
from importlib import resources
from typing import Any

import numpy as np
import zenoh
from fastapi import Depends, FastAPI, Header, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from services.gateway.defaults import MAX_BODY_BYTES, MAX_TASKS, POST_BURST, POST_RATE_PER_S
from shared.codec import CodecError
from shared.discovery import health_answers, live_services
from shared.keys import ROOT, Keys, check_chunk
from shared.messages import (
    TASK_ACK_TIMEOUT_S,
    CameraFrame,
    ControllerStatus,
    MotionChunk,
    RobotState,
    TaskCommand,
    TaskStatus,
)
from shared.pubsub import MessagePublisher, WorkerSubscriber, subscribe, undeclare
from shared.session import ZenohSettings

TERMINAL = ("succeeded", "failed", "stopped")
SCENE_SOURCES = ("sim", "controller")  # who owns the scene and acknowledges a start
TASK_SERVICES = ("policy", "controller", "sim")  # a task fails when one of these goes away
SEED_MAX = 2**31 - 1
HEALTH_CACHE_S = 5.0
CAMERA_IDLE_S = 30.0  # a camera nobody looked at for this long is unsubscribed


class TaskRequest(BaseModel):
    # NaN and infinity are refused by the model (and never echoed: JSON cannot carry them).
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    instruction: str = Field(default="", max_length=1000, description="language instruction (task default if empty)")
    task: str = Field(min_length=1, max_length=64, description="task name: erase, pivot, cup_dispense, pick_place")
    robot: str = Field(default="", max_length=64, description="robot name (default: the gateway's robot)")
    max_duration_s: float = Field(default=120.0, gt=0.0, le=3600.0, description="stop the task after this long")
    seed: int | None = Field(default=None, ge=0, le=SEED_MAX, description="scene seed (sim)")


class TaskInfo(BaseModel):
    task_id: str
    task: str
    robot: str
    instruction: str
    seed: int | None
    state: str  # pending | running | succeeded | failed | stopped
    success: bool | None = None
    metric: float = 0.0  # the task's metric: erased fraction for erase, 0/1 elsewhere
    peak_force_n: float = 0.0
    reason: str = ""
    elapsed_s: float = 0.0
    started_at_ns: int
    finished_at_ns: int | None = None
    max_duration_s: float
    source: str = ""
    acknowledged_by: list[str] = Field(default_factory=list)  # scene owner and policy, as they took it


class RobotLink:
    """What the gateway follows of one served robot: its task status, state, chunks and cameras."""

    def __init__(self, gateway: Gateway, robot: str, keys: Keys) -> None:
        self.robot, self.keys = robot, keys
        s = gateway.session
        self.commands = MessagePublisher(s, keys.task_command, first_put_wait_s=0.5)
        self.state: RobotState | None = None
        self.chunk: MotionChunk | None = None
        self.controller: ControllerStatus | None = None
        self.active: str | None = None
        self.frames: dict[str, tuple[CameraFrame, float]] = {}  # name -> (frame, arrival)
        self._camera_sub: WorkerSubscriber | None = None
        self._camera_wanted = 0.0
        self._gateway = gateway
        self._subs = [
            subscribe(s, keys.task_status, TaskStatus, self._on_status),
            subscribe(s, keys.robot_state, RobotState, self._on_state),
            subscribe(s, keys.policy_chunk, MotionChunk, self._on_chunk),
            subscribe(s, keys.controller_status, ControllerStatus, self._on_controller),
        ]

    def _on_status(self, st: TaskStatus, _sample: zenoh.Sample) -> None:
        self._gateway.on_status(self, st)

    def _on_chunk(self, chunk: MotionChunk, _sample: zenoh.Sample) -> None:
        self.chunk = chunk

    def _on_controller(self, st: ControllerStatus, _sample: zenoh.Sample) -> None:
        self.controller = st

    def _on_state(self, st: RobotState, _sample: zenoh.Sample) -> None:
        self.state = st
        task = self._gateway.tasks.get(self.active) if self.active else None
        if task is not None and task.state == "running":
            task.peak_force_n = max(task.peak_force_n, float(np.linalg.norm(st.wrench_tcp[3:])))

    def frame(self, name: str) -> CameraFrame | None:
        """The newest frame of camera `name`; cameras are subscribed only while someone looks."""
        self._camera_wanted = time.monotonic()
        if self._camera_sub is None:
            self._camera_sub = WorkerSubscriber(
                self._gateway.session, self.keys.cameras, CameraFrame, self._on_frame, capacity=4, name="gw-cameras"
            )
        got = self.frames.get(name)
        return got[0] if got is not None else None

    def _on_frame(self, frame: CameraFrame, _sample: zenoh.Sample) -> None:
        if len(self.frames) < 16 or frame.name in self.frames:  # bounded: a camera set, not a flood of names
            self.frames[frame.name] = (frame, time.monotonic())

    def drop_idle_cameras(self) -> None:
        if self._camera_sub is not None and time.monotonic() - self._camera_wanted > CAMERA_IDLE_S:
            self._camera_sub.close()
            self._camera_sub = None
            self.frames.clear()

    def close(self) -> None:
        undeclare(self._subs, self._camera_sub, self.commands)


class TokenBucket:
    """`rate` requests a second on average, bursts of `burst`."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, burst
        self.level, self.t = float(burst), time.monotonic()

    def take(self) -> float:
        """0 when a request may go now, else the seconds until one may."""
        now = time.monotonic()
        self.level = min(self.burst, self.level + (now - self.t) * self.rate)
        self.t = now
        if self.level >= 1.0:
            self.level -= 1.0
            return 0.0
        return (1.0 - self.level) / self.rate


class Gateway:
    def __init__(
        self,
        session: zenoh.Session,
        settings: ZenohSettings,
        *,
        robots: tuple[str, ...] = (),
        ack_timeout_s: float = TASK_ACK_TIMEOUT_S,
        max_tasks: int = MAX_TASKS,
        post_rate_per_s: float = POST_RATE_PER_S,
        post_burst: int = POST_BURST,
    ) -> None:
        self.session, self.settings = session, settings
        self.default_robot = settings.robot
        self.configured = tuple(dict.fromkeys((self.default_robot, *(check_chunk(r, "robot") for r in robots))))
        self.ack_timeout_s, self.max_tasks = ack_timeout_s, max_tasks
        self.post_rate_per_s, self.post_burst = post_rate_per_s, post_burst
        self.tasks: OrderedDict[str, TaskInfo] = OrderedDict()
        self.lock = threading.Lock()
        self.robots: dict[str, RobotLink] = {}
        self.alive: dict[str, set[str]] = {}  # robot -> services holding a liveliness token
        self._health_cache: dict[str, tuple[float, dict[str, dict]]] = {}
        self._buckets: dict[str, TokenBucket] = {}
        self._prefixes = {settings.keys.prefix: self.default_robot}
        # One liveliness subscription for every robot (history: the tokens already there), so
        # that the robots served and the services alive are known without a query per request.
        self._alive_subs = [
            session.liveliness().declare_subscriber(f"{ROOT}/*/alive/*", self._on_liveliness, history=True)
        ]
        if not settings.keys.prefix.startswith(f"{ROOT}/") or settings.keys.prefix.count("/") != 1:
            self._alive_subs.append(
                session.liveliness().declare_subscriber(
                    settings.keys.key("alive", "*"), self._on_liveliness, history=True
                )
            )
        for robot in self.configured:
            self.link(robot)
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, name="gateway-watchdog", daemon=True)
        self._watchdog.start()

    # -- robots and their services -------------------------------------------------------------
    def keys_for(self, robot: str) -> Keys:
        return self.settings.keys if robot == self.default_robot else Keys.for_robot(robot)

    def _robot_of(self, key: str) -> tuple[str, str] | None:
        prefix, _, service = key.rpartition("/alive/")
        if prefix in self._prefixes:
            return self._prefixes[prefix], service
        root, _, robot = prefix.partition("/")
        if root != ROOT or not robot or "/" in robot:
            return None
        if robot == self.default_robot and prefix != self.settings.keys.prefix:
            return None  # another deployment's robot of the same name under the standard prefix
        return robot, service

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        got = self._robot_of(str(sample.key_expr))
        if got is None:
            return
        robot, service = got
        with self.lock:
            services = self.alive.setdefault(robot, set())
            if sample.kind == zenoh.SampleKind.DELETE:
                services.discard(service)
                if not services and robot not in self.configured and len(self.alive) > 256:
                    del self.alive[robot]
            else:
                services.add(service)
            self._health_cache.pop(robot, None)
            link = self.robots.get(robot)
            active = link.active if link is not None else None
        if sample.kind == zenoh.SampleKind.DELETE and service in TASK_SERVICES and active:
            # A service that runs the task went away (crash, kill): the task fails, saying which.
            self.fail(active, f"{service} service went away during the task")

    def served(self) -> list[str]:
        with self.lock:
            live = [r for r, s in self.alive.items() if "controller" in s and r not in self.configured]
        return [*self.configured, *sorted(live)]

    def link_for(self, robot: str) -> RobotLink:
        """The link to a served robot, or 404 naming the robots served."""
        try:
            check_chunk(robot, "robot")
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        served = self.served()
        if robot not in served:
            raise HTTPException(
                status_code=404,
                detail=f"unknown robot {robot!r}: this gateway serves {', '.join(served)} "
                "(its configured robots and those with a live controller)",
            )
        return self.link(robot)

    def link(self, robot: str) -> RobotLink:
        with self.lock:
            link = self.robots.get(robot)
            if link is None:
                link = self.robots[robot] = RobotLink(self, robot, self.keys_for(robot))
            return link

    def services_alive(self, robot: str) -> set[str]:
        with self.lock:
            return set(self.alive.get(robot, ()))

    def health_of(self, robot: str) -> dict[str, dict]:
        """Health details of the robot's controller and sim (what their scene offers), cached."""
        now = time.monotonic()
        with self.lock:
            cached = self._health_cache.get(robot)
        if cached is not None and now - cached[0] < HEALTH_CACHE_S:
            return cached[1]
        keys = self.keys_for(robot)
        out: dict[str, dict] = {}
        for h in health_answers(self.session, keys, timeout_s=0.5):
            if h.service in ("controller", "sim"):
                out[h.service] = dict(h.detail)
        with self.lock:
            self._health_cache[robot] = (now, out)
        return out

    def offered_tasks(self, robot: str) -> list[str] | None:
        """The tasks the robot's scene declares in its health (`tasks`, a comma list), or None."""
        for detail in self.health_of(robot).values():
            tasks = detail.get("tasks")
            if isinstance(tasks, str) and tasks:
                return sorted(t for t in tasks.split(",") if t)
        return None

    def rate_limit(self, token_key: str) -> None:
        with self.lock:
            bucket = self._buckets.get(token_key)
            if bucket is None:
                if len(self._buckets) > 64:  # only the token and "anonymous" in practice; stay bounded anyway
                    self._buckets.clear()
                bucket = self._buckets[token_key] = TokenBucket(self.post_rate_per_s, self.post_burst)
            wait = bucket.take()
        if wait > 0:
            raise HTTPException(
                status_code=429,
                detail=f"too many requests: at most {self.post_rate_per_s:g} POSTs a second "
                f"(bursts of {self.post_burst}) per token; retry in {wait:.1f} s",
                headers={"Retry-After": str(max(1, math.ceil(wait)))},
            )

    # -- task lifecycle ------------------------------------------------------------------------
    def on_status(self, link: RobotLink, st: TaskStatus) -> None:
        if not st.task_id:
            return
        adopt = False
        with self.lock:
            task = self.tasks.get(st.task_id)
            if task is None:
                # A task running that this gateway did not start (it restarted during the task):
                # adopt it, so that the robot reads busy, the task can be followed and stopped.
                adopt = st.source in SCENE_SOURCES and st.state == "running" and link.active is None
                if adopt:
                    task = TaskInfo(
                        task_id=st.task_id,
                        task=st.task,
                        robot=link.robot,
                        instruction=st.instruction,
                        seed=None,
                        state="running",
                        started_at_ns=time.time_ns() - int(st.elapsed_s * 1e9),
                        max_duration_s=3600.0,
                        reason="adopted: started before this gateway",
                        acknowledged_by=[st.source, "policy"],
                    )
                    self._add(task)
                    link.active = task.task_id
                return
            if task.state in TERMINAL:
                return
            if st.source == "policy":
                if st.state == "running" and "policy" not in task.acknowledged_by:
                    task.acknowledged_by.append("policy")
                if st.state != "failed":
                    return  # the scene's status (sim / controller) tells the outcome; the policy only its refusals
            elif st.state != "idle" and st.source not in task.acknowledged_by:
                task.acknowledged_by.append(st.source or "scene")
            if st.state != "idle":
                task.state = st.state
            task.metric, task.reason, task.source = st.metric, st.reason, st.source
            task.elapsed_s = st.elapsed_s
            if st.state in TERMINAL:
                task.success = st.state == "succeeded"
                task.finished_at_ns = time.time_ns()
                if link.active == task.task_id:
                    link.active = None

    def _add(self, task: TaskInfo) -> None:
        """Into the table (lock held), which keeps at most max_tasks: the oldest finished go first."""
        self.tasks[task.task_id] = task
        if len(self.tasks) > self.max_tasks:
            excess = len(self.tasks) - self.max_tasks
            for old in [t for t, info in self.tasks.items() if info.state in TERMINAL][:excess]:
                del self.tasks[old]

    def start(self, req: TaskRequest) -> TaskInfo:
        robot = req.robot or self.default_robot
        try:
            check_chunk(req.task, "task")
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        link = self.link_for(robot)
        alive = self.services_alive(robot)
        missing = [s for s in ("controller", "policy") if s not in alive]
        if missing:
            raise HTTPException(
                status_code=503,
                detail=f"robot {robot!r} cannot run a task now: no live {' and no live '.join(missing)} "
                f"(liveliness {link.keys.key('alive', '<service>')}; a restarting service is back in seconds)",
            )
        offered = self.offered_tasks(robot)
        if offered is not None and req.task not in offered:
            raise HTTPException(
                status_code=422,
                detail=f"unknown task {req.task!r}: robot {robot!r}'s scene offers {', '.join(offered)}",
            )
        now = time.time_ns()
        with self.lock:
            active = self.tasks.get(link.active) if link.active else None
            if active is not None and active.state not in TERMINAL:
                raise HTTPException(status_code=409, detail=f"robot {robot!r} is busy with task {active.task_id}")
            task = TaskInfo(
                task_id=uuid.uuid4().hex[:12],
                task=req.task,
                robot=robot,
                instruction=req.instruction,
                seed=req.seed,
                state="pending",
                started_at_ns=now,
                max_duration_s=req.max_duration_s,
            )
            self._add(task)
            link.active = task.task_id
        try:
            link.commands.put(
                TaskCommand(
                    stamp_ns=now,
                    command="start",
                    task_id=task.task_id,
                    task=req.task,
                    instruction=req.instruction,
                    seed=req.seed,
                )
            )
        except (CodecError, ValueError) as exc:  # the request passed validation: this is a bug, say so as such
            self.fail(task.task_id, f"could not publish the start: {exc}")
            raise HTTPException(status_code=422, detail=f"cannot start the task: {exc}") from None
        return task

    def get(self, task_id: str) -> TaskInfo:
        with self.lock:
            task = self.tasks.get(task_id)
        if task is None:
            raise HTTPException(status_code=404, detail=f"no task {task_id!r} was started by this gateway")
        return task

    def fail(self, task_id: str, reason: str) -> None:
        with self.lock:
            task = self.tasks.get(task_id)
            if task is None or task.state in TERMINAL:
                return
            task.state, task.success, task.reason = "failed", False, reason
            task.finished_at_ns = time.time_ns()
            link = self.robots.get(task.robot)
            if link is not None and link.active == task_id:
                link.active = None
        # The stop names the task: a late start is undone, and nobody else's task is touched.
        self.robots[task.robot].commands.put(
            TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id=task_id, task=task.task)
        )

    def stop(self, task_id: str, reason: str = "stopped by request") -> TaskInfo:
        task = self.get(task_id)
        self.robots[task.robot].commands.put(
            TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id=task_id, task=task.task)
        )
        with self.lock:
            if task.state not in TERMINAL:
                task.state, task.success, task.reason = "stopped", False, reason
                task.finished_at_ns = time.time_ns()
                link = self.robots.get(task.robot)
                if link is not None and link.active == task_id:
                    link.active = None
        return task

    def _watch(self) -> None:
        while not self._stop.wait(0.1):
            now = time.time_ns()
            late, unacked = [], []
            with self.lock:
                for t in self.tasks.values():
                    if t.state in TERMINAL:
                        continue
                    age_s = (now - t.started_at_ns) / 1e9
                    missing = [w for w in ("scene", "policy") if not self._acked(t, w)]
                    if missing and age_s > self.ack_timeout_s:
                        unacked.append((t.task_id, missing))
                    elif age_s > t.max_duration_s:
                        late.append(t.task_id)
            for task_id, missing in unacked:
                who = " and ".join("the controller (scene)" if w == "scene" else "the policy" for w in missing)
                self.fail(task_id, f"not acknowledged: {who} did not take the start within {self.ack_timeout_s:g} s")
            for task_id in late:
                self.stop(task_id, reason="max_duration_s exceeded")
            for link in list(self.robots.values()):
                link.drop_idle_cameras()

    @staticmethod
    def _acked(task: TaskInfo, who: str) -> bool:
        if who == "policy":
            return "policy" in task.acknowledged_by
        return any(s in task.acknowledged_by for s in (*SCENE_SOURCES, "scene"))

    def close(self) -> None:
        self._stop.set()
        self._watchdog.join(2.0)
        for sub in self._alive_subs:
            sub.undeclare()
        for link in self.robots.values():
            link.close()


# --- small helpers for the routes -----------------------------------------------------------------


def png(rgb: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 image as PNG (zlib only: the gateway needs no imaging library)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 3)) + chunk(b"IEND", b"")


def _jsonable(value: Any) -> Any:
    """Validation details without values JSON cannot carry (NaN, infinity, bytes): their repr."""
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    return str(value)


def _static(name: str) -> str:
    return resources.files("services.gateway").joinpath("static", name).read_text()


def create_app(gateway: Gateway, token: str | None = None) -> FastAPI:
    def authorised(authorization: str | None = Header(default=None)) -> None:
        if token is None:
            return
        given = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            raise HTTPException(
                status_code=401, detail="missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    def token_key(authorization: str | None = Header(default=None)) -> str:
        given = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
        return hashlib.sha256(given.encode()).hexdigest()[:16] if given else "anonymous"

    def limited(key: str = Depends(token_key)) -> None:
        gateway.rate_limit(key)

    app = FastAPI(title="CompVLA gateway", description=__doc__.split("\n\n")[0])
    api = [Depends(authorised)]

    @app.exception_handler(RequestValidationError)
    async def invalid_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [
            {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")} for e in exc.errors()
        ]
        return JSONResponse(status_code=422, content={"detail": _jsonable(errors)})

    @app.middleware("http")
    async def bounded_body(request: Request, call_next):
        # The body is refused before it is read when it announces itself too large.
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return JSONResponse(status_code=413, content={"detail": f"request body over {MAX_BODY_BYTES} bytes"})
        return await call_next(request)

    @app.get("/", include_in_schema=False)
    def console() -> HTMLResponse:
        return HTMLResponse(_static("index.html"))

    @app.get("/console.js", include_in_schema=False)
    def console_js() -> Response:
        return Response(_static("console.js"), media_type="text/javascript")

    # The rate limit runs after authorisation: an anonymous flood cannot use up the token's budget.
    @app.post("/v1/tasks", status_code=202, response_model=TaskInfo, dependencies=[*api, Depends(limited)])
    def start_task(req: TaskRequest) -> TaskInfo:
        return gateway.start(req)

    @app.get("/v1/tasks", response_model=list[TaskInfo], dependencies=api)
    def list_tasks() -> list[TaskInfo]:
        with gateway.lock:
            return list(gateway.tasks.values())

    @app.get("/v1/tasks/{task_id}", response_model=TaskInfo, dependencies=api)
    def get_task(task_id: str) -> TaskInfo:
        return gateway.get(task_id)

    @app.post("/v1/tasks/{task_id}/stop", response_model=TaskInfo, dependencies=[*api, Depends(limited)])
    def stop_task(task_id: str) -> TaskInfo:
        return gateway.stop(task_id)

    @app.get("/v1/health", dependencies=api)
    def health() -> dict:
        keys = gateway.settings.keys
        return {"gateway": "ok", "prefix": keys.prefix, "services": live_services(gateway.session, keys, timeout_s=0.5)}

    @app.get("/v1/robots", dependencies=api)
    def robots() -> dict:
        out = {}
        for robot in gateway.served():
            alive = sorted(gateway.services_alive(robot))
            link = gateway.robots.get(robot)
            active = gateway.tasks.get(link.active) if link is not None and link.active else None
            out[robot] = {
                "services": alive,
                "tasks": gateway.offered_tasks(robot) if "controller" in alive or "sim" in alive else None,
                "active_task": active.task_id if active is not None else None,
            }
        return {"default": gateway.default_robot, "robots": out}

    @app.get("/v1/robots/{robot}/state", dependencies=api)
    def robot_state(robot: str) -> dict:
        link = gateway.link_for(robot)
        if link.state is None:
            raise HTTPException(status_code=404, detail=f"no state received from robot {robot!r} yet")
        return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in link.state.__dict__.items()}

    @app.get("/v1/robots/{robot}/telemetry", dependencies=api)
    def telemetry(robot: str) -> dict:
        """What the console plots: the contact force, and the stiffness and displacement asked for now."""
        link = gateway.link_for(robot)
        st, chunk, ctrl = link.state, link.chunk, link.controller
        out: dict[str, Any] = {"robot": robot, "stamp_ns": time.time_ns()}
        if st is not None:
            out.update(
                state_stamp_ns=st.stamp_ns,
                force=st.wrench_tcp[3:].tolist(),
                force_norm=float(np.linalg.norm(st.wrench_tcp[3:])),
                torque=st.wrench_tcp[:3].tolist(),
                tcp_pose=st.tcp_pose.tolist(),
                mode=st.mode,
            )
        if chunk is not None:
            # The chunk's step that applies now (step i at obs_stamp + (i + 1) dt), as the controller samples it.
            i = int(np.clip((time.time_ns() - chunk.obs_stamp_ns) / (chunk.dt * 1e9) - 1, 0, chunk.T - 1))
            out.update(
                chunk_seq=chunk.seq,
                stiffness=chunk.stiffness[i].tolist(),
                displacement=chunk.displacement[i].tolist(),
            )
        if ctrl is not None:
            out["controller_mode"] = ctrl.mode
            if getattr(ctrl, "energy_tank_max_j", 0.0) > 0.0:  # the tank is on
                out["energy_tank_j"] = float(ctrl.energy_tank_j)
                out["energy_tank_max_j"] = float(ctrl.energy_tank_max_j)
        active = gateway.tasks.get(link.active) if link.active else None
        out["active_task"] = active.task_id if active is not None else None
        return out

    @app.get("/v1/robots/{robot}/cameras/{name}.png", dependencies=api)
    def camera(robot: str, name: str) -> Response:
        link = gateway.link_for(robot)
        try:
            check_chunk(name, "camera name")
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        frame = link.frame(name)
        if frame is None:
            have = ", ".join(sorted(link.frames)) or "none yet"
            raise HTTPException(status_code=404, detail=f"no frame from camera {name!r} (cameras seen: {have})")
        if frame.encoding == "jpeg":
            return Response(frame.data.tobytes(), media_type="image/jpeg", headers={"Cache-Control": "no-store"})
        return Response(png(frame.data), media_type="image/png", headers={"Cache-Control": "no-store"})

    return app
