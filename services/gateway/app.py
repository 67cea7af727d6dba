"""The REST side of the gateway: a task instruction in, an episode started over zenoh.

    POST /v1/tasks                 {"instruction", "task", "robot", "max_duration_s", "seed"} -> 202 {"task_id", ...}
    GET  /v1/tasks                 the tasks this gateway started
    GET  /v1/tasks/{task_id}       state, timing and metrics (success, erased fraction, peak force, reason)
    POST /v1/tasks/{task_id}/stop
    GET  /v1/health                the live services (liveliness tokens + health answers)
    GET  /v1/robots/{robot}/state  the latest RobotState of a robot

Every route needs `Authorization: Bearer <token>` when the gateway has a token (401 otherwise).
One task at a time per robot: a second start while one runs answers 409. Starting publishes a
TaskCommand `start` on `compvla/<robot>/task/command`; the services that run it report on
`…/task/status`, which the gateway follows, with the peak contact force from `…/robot/state`.
A task that outlives its `max_duration_s` is stopped. The gateway imports no service and no
GPU stack: it speaks only the contracts in `shared/`.
"""

from __future__ import annotations

import hmac
import threading
import time
import uuid
from collections import OrderedDict

import numpy as np
import zenoh
from fastapi import Depends, FastAPI, Header, HTTPException
from pydantic import BaseModel, Field

from shared.discovery import live_services
from shared.keys import Keys, check_chunk
from shared.messages import RobotState, TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe
from shared.session import ZenohSettings

MAX_TASKS = 1000  # kept in memory; the oldest finished ones are forgotten first
TERMINAL = ("succeeded", "failed", "stopped")


class TaskRequest(BaseModel):
    instruction: str = Field(default="", max_length=1000, description="language instruction (task default if empty)")
    task: str = Field(min_length=1, max_length=64, description="task name: erase, pivot, cup_dispense, pick_place")
    robot: str = Field(default="", max_length=64, description="robot name (default: the gateway's robot)")
    max_duration_s: float = Field(default=120.0, gt=0.0, le=3600.0, description="stop the task after this long")
    seed: int | None = Field(default=None, ge=0, description="scene seed (sim)")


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


class RobotLink:
    """What the gateway follows of one robot: its task status and state."""

    def __init__(self, gateway: Gateway, keys: Keys) -> None:
        self.keys = keys
        s = gateway.session
        self.commands = MessagePublisher(s, keys.task_command, first_put_wait_s=0.5)
        self.state: RobotState | None = None
        self.active: str | None = None
        self._gateway = gateway
        self._subs = [
            subscribe(s, keys.task_status, TaskStatus, self._on_status),
            subscribe(s, keys.robot_state, RobotState, self._on_state),
            s.liveliness().declare_subscriber(keys.key("alive", "*"), self._on_liveliness),
        ]

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        """A service that runs the task went away (crash, kill): the task fails, saying which."""
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        service = str(sample.key_expr).rsplit("/", 1)[-1]
        if service in ("policy", "controller", "sim") and self.active:
            self._gateway.fail(self.active, f"{service} service went away during the task")

    def _on_status(self, st: TaskStatus, _sample: zenoh.Sample) -> None:
        self._gateway.on_status(self, st)

    def _on_state(self, st: RobotState, _sample: zenoh.Sample) -> None:
        self.state = st
        task = self._gateway.tasks.get(self.active) if self.active else None
        if task is not None and task.state == "running":
            task.peak_force_n = max(task.peak_force_n, float(np.linalg.norm(st.wrench_tcp[3:])))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self.commands.close()


class Gateway:
    def __init__(self, session: zenoh.Session, settings: ZenohSettings) -> None:
        self.session, self.settings = session, settings
        self.default_robot = settings.robot
        self.tasks: OrderedDict[str, TaskInfo] = OrderedDict()
        self.lock = threading.Lock()
        self.robots: dict[str, RobotLink] = {}
        self.link(self.default_robot)
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch_durations, name="gateway-durations", daemon=True)
        self._watchdog.start()

    def link(self, robot: str) -> RobotLink:
        with self.lock:
            link = self.robots.get(robot)
            if link is None:
                keys = self.settings.keys if robot == self.default_robot else Keys.for_robot(robot)
                link = self.robots[robot] = RobotLink(self, keys)
            return link

    def on_status(self, link: RobotLink, st: TaskStatus) -> None:
        with self.lock:
            task = self.tasks.get(st.task_id)
            if task is None or task.state in TERMINAL:
                return
            if st.source == "policy" and st.state != "failed":
                return  # the scene's status (sim / controller) tells the outcome; the policy only its refusals
            task.state = st.state if st.state != "idle" else task.state
            task.metric, task.reason, task.source = st.metric, st.reason, st.source
            task.elapsed_s = st.elapsed_s
            if st.state in TERMINAL:
                task.success = st.state == "succeeded"
                task.finished_at_ns = time.time_ns()
                if link.active == task.task_id:
                    link.active = None

    def start(self, req: TaskRequest) -> TaskInfo:
        robot = req.robot or self.default_robot
        try:
            check_chunk(req.task, "task")
            check_chunk(robot, "robot")
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        link = self.link(robot)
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
            self.tasks[task.task_id] = task
            link.active = task.task_id
            while len(self.tasks) > MAX_TASKS:
                self.tasks.popitem(last=False)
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
        return task

    def _watch_durations(self) -> None:
        while not self._stop.wait(0.5):
            now = time.time_ns()
            with self.lock:
                late = [
                    t.task_id
                    for t in self.tasks.values()
                    if t.state not in TERMINAL and now - t.started_at_ns > t.max_duration_s * 1e9
                ]
            for task_id in late:
                self.stop(task_id, reason="max_duration_s exceeded")

    def close(self) -> None:
        self._stop.set()
        for link in self.robots.values():
            link.close()


def create_app(gateway: Gateway, token: str | None = None) -> FastAPI:
    def authorised(authorization: str | None = Header(default=None)) -> None:
        if token is None:
            return
        given = authorization[7:] if authorization and authorization.startswith("Bearer ") else ""
        if not hmac.compare_digest(given.encode(), token.encode()):
            raise HTTPException(
                status_code=401, detail="missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
            )

    app = FastAPI(title="CompVLA gateway", description=__doc__.split("\n\n")[0], dependencies=[Depends(authorised)])

    @app.post("/v1/tasks", status_code=202, response_model=TaskInfo)
    def start_task(req: TaskRequest) -> TaskInfo:
        return gateway.start(req)

    @app.get("/v1/tasks", response_model=list[TaskInfo])
    def list_tasks() -> list[TaskInfo]:
        with gateway.lock:
            return list(gateway.tasks.values())

    @app.get("/v1/tasks/{task_id}", response_model=TaskInfo)
    def get_task(task_id: str) -> TaskInfo:
        return gateway.get(task_id)

    @app.post("/v1/tasks/{task_id}/stop", response_model=TaskInfo)
    def stop_task(task_id: str) -> TaskInfo:
        return gateway.stop(task_id)

    @app.get("/v1/health")
    def health() -> dict:
        keys = gateway.settings.keys
        return {"gateway": "ok", "prefix": keys.prefix, "services": live_services(gateway.session, keys, timeout_s=0.5)}

    @app.get("/v1/robots/{robot}/state")
    def robot_state(robot: str) -> dict:
        link = gateway.robots.get(robot)
        if link is None or link.state is None:
            raise HTTPException(status_code=404, detail=f"no state received from robot {robot!r}")
        return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in link.state.__dict__.items()}

    return app
