"""The REST side of the gateway: a task instruction in, an episode started over zenoh.

    POST /episodes               {"task": "erase", "instruction": "...", "seed": 3} -> 202 {"task_id", ...}
    GET  /episodes               every episode this gateway started, with its latest status
    GET  /episodes/{task_id}     the latest TaskStatus of one episode ("pending" until one arrives)
    POST /episodes/{task_id}/stop
    GET  /health                 the gateway and every live service (liveliness + health answers)

Starting an episode publishes a TaskCommand `start` on `…/task/command`; the services that
run it (policy, controller, sim, recorder) report on `…/task/status`, which the gateway
follows. It imports no service and no GPU stack: it speaks only the contracts in `shared/`.
"""

from __future__ import annotations

import threading
import time
import uuid
from collections import OrderedDict

import zenoh
from fastapi import FastAPI, HTTPException
from pydantic import BaseModel, Field

from shared.discovery import live_services
from shared.keys import Keys, check_chunk
from shared.messages import TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher, subscribe

MAX_EPISODES = 1000  # kept in memory; the oldest are forgotten first


class EpisodeRequest(BaseModel):
    task: str = Field(min_length=1, max_length=64, description="task name, e.g. erase, pivot, cup_dispense")
    instruction: str = Field(default="", max_length=1000, description="language instruction (task default if empty)")
    seed: int | None = Field(default=None, ge=0, description="scene seed (sim)")


class EpisodeInfo(BaseModel):
    task_id: str
    task: str
    instruction: str
    seed: int | None
    state: str
    metric: float = 0.0
    reason: str = ""
    elapsed_s: float = 0.0
    source: str = ""
    started_at_ns: int


class Gateway:
    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.session, self.keys = session, keys
        self.commands = MessagePublisher(session, keys.task_command, first_put_wait_s=0.5)
        self.episodes: OrderedDict[str, EpisodeInfo] = OrderedDict()
        self.lock = threading.Lock()
        self._sub = subscribe(session, keys.task_status, TaskStatus, self._on_status)

    def _on_status(self, st: TaskStatus, _sample: zenoh.Sample) -> None:
        with self.lock:
            ep = self.episodes.get(st.task_id)
            if ep is not None:
                ep.state, ep.metric, ep.reason = st.state, st.metric, st.reason
                ep.elapsed_s, ep.source = st.elapsed_s, st.source

    def start(self, req: EpisodeRequest) -> EpisodeInfo:
        try:
            check_chunk(req.task, "task")
        except ValueError as exc:
            raise HTTPException(status_code=422, detail=str(exc)) from None
        task_id = uuid.uuid4().hex[:12]
        now = time.time_ns()
        ep = EpisodeInfo(
            task_id=task_id,
            task=req.task,
            instruction=req.instruction,
            seed=req.seed,
            state="pending",
            started_at_ns=now,
        )
        with self.lock:
            self.episodes[task_id] = ep
            while len(self.episodes) > MAX_EPISODES:
                self.episodes.popitem(last=False)
        self.commands.put(
            TaskCommand(
                stamp_ns=now,
                command="start",
                task_id=task_id,
                task=req.task,
                instruction=req.instruction,
                seed=req.seed,
            )
        )
        return ep

    def get(self, task_id: str) -> EpisodeInfo:
        with self.lock:
            ep = self.episodes.get(task_id)
        if ep is None:
            raise HTTPException(status_code=404, detail=f"no episode {task_id!r} was started by this gateway")
        return ep

    def stop(self, task_id: str) -> EpisodeInfo:
        ep = self.get(task_id)
        self.commands.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id=task_id, task=ep.task))
        return ep

    def close(self) -> None:
        self._sub.undeclare()
        self.commands.close()


def create_app(gateway: Gateway) -> FastAPI:
    app = FastAPI(title="CompVLA gateway", description=__doc__.split("\n\n")[0])

    @app.post("/episodes", status_code=202, response_model=EpisodeInfo)
    def start_episode(req: EpisodeRequest) -> EpisodeInfo:
        return gateway.start(req)

    @app.get("/episodes", response_model=list[EpisodeInfo])
    def list_episodes() -> list[EpisodeInfo]:
        with gateway.lock:
            return list(gateway.episodes.values())

    @app.get("/episodes/{task_id}", response_model=EpisodeInfo)
    def get_episode(task_id: str) -> EpisodeInfo:
        return gateway.get(task_id)

    @app.post("/episodes/{task_id}/stop", response_model=EpisodeInfo)
    def stop_episode(task_id: str) -> EpisodeInfo:
        return gateway.stop(task_id)

    @app.get("/health")
    def health() -> dict:
        return {
            "gateway": "ok",
            "prefix": gateway.keys.prefix,
            "services": live_services(gateway.session, gateway.keys, timeout_s=0.5),
        }

    return app
