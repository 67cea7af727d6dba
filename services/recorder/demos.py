"""`compvla-recorder demos`: unattended teleoperated demonstrations in the MuJoCo sim.

The same path as a human demonstration, with the human replaced by a scripted operator:
the follower is `compvla-controller --backend sim-inproc --teleop` (started here as a child
process unless `--no-controller` says one runs already), the operator (services.recorder.operators)
publishes leader targets on `…/teleop/target` and feels the contact wrench on `…/robot/state`,
and the recorder captures every stream over zenoh into one MCAP file per episode. Episode i
uses scene seed `seed + i`; the outcome the sim reports becomes the episode's metadata.

That is the realtime path (`--realtime`), for a follower that runs on its own. The default,
`run_lockstep_demos` (lockstep.py), runs the same follower, operator and recording in this
process on the sim's clock, several times faster than real time, into the same MCAP files.

Both resume: a seed with a finished episode in OUT is skipped; one left partial (a killed run),
or repaired as interrupted, is recorded again.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import se3
from shared.episode import Acknowledgements, EpisodeStart
from shared.keys import Keys
from shared.messages import RobotState, SceneObjects, TaskCommand, TaskStatus, TeleopTarget
from shared.pubsub import MessagePublisher, subscribe, undeclare

from .capture import PARTIAL, Recorder, episode_suffix
from .operators import OPERATORS, make_operator

log = logging.getLogger("compvla.recorder.demos")
TARGET_HZ = 200.0
AFTER_SUCCESS_S = 1.0  # s the operator goes on after the sim reports success (recorded too)


@dataclass
class DemoResult:
    seed: int
    state: str
    metric: float
    reason: str
    duration_s: float  # wall time of the episode
    sim_s: float = 0.0  # lockstep: sim time of the episode, from its reset
    wall_s: float = 0.0
    skipped: str = ""  # the finished episode that made recording this seed unnecessary

    @property
    def realtime_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else 0.0


def task_id_of(task: str, seed: int) -> str:
    return f"demo-{task}-{seed}"


def _outcome_of(path: Path) -> str:
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    except Exception:  # unreadable: not a finished episode
        return "interrupted"
    return meta.get("episode", {}).get("outcome", "interrupted")


def finished_episode(out: Path, task: str, seed: int) -> Path | None:
    """The finished recording of this task and seed in `out`, if there is one (not a repaired
    interrupted one: that is recorded again)."""
    suffix = episode_suffix(task_id_of(task, seed), task)
    for path in sorted(out.glob(f"*{suffix}.mcap")):
        if _outcome_of(path) != "interrupted":
            return path
    return None


def clear_interrupted(out: Path, task: str, seed: int) -> list[Path]:
    """Remove what a killed run left of this seed (partial files, interrupted repairs)."""
    suffix = episode_suffix(task_id_of(task, seed), task)
    gone = sorted(out.glob(f"*{suffix}{PARTIAL}"))
    gone += [p for p in sorted(out.glob(f"*{suffix}.mcap")) if _outcome_of(p) == "interrupted"]
    for path in gone:
        path.unlink()
    return gone


def check_out_dir(out: Path) -> None:
    """OUT exists as a writable directory afterwards, or OSError says why not."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot create the output directory {out}: {exc.strerror or exc}") from exc
    probe = out / f".write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"cannot write to the output directory {out}: {exc.strerror or exc}") from exc


def progress_line(i: int, n: int, r: DemoResult, results: list[DemoResult]) -> str:
    done = [x for x in results if not x.skipped]
    ok = sum(x.state == "succeeded" for x in done)
    if r.skipped:
        return f"[{i}/{n}] seed {r.seed}: recorded already ({Path(r.skipped).name}), skipped"
    timing = f"{r.duration_s:.1f} s"
    if r.sim_s > 0:
        timing = f"{r.sim_s:.1f} s sim in {r.wall_s:.1f} s wall, {r.realtime_factor:.1f}x real time"
    reason = f" {r.reason}" if r.reason else ""
    return f"[{i}/{n}] seed {r.seed}: {r.state} metric {r.metric:.2f}{reason} ({timing}) - {ok}/{len(done)} succeeded"


@dataclass
class _Latest:
    """What the operator sees: the newest RobotState, TaskStatus and SceneObjects, and the
    follower's acknowledgements of task starts (shared.episode, the policy server's handshake)."""

    state: RobotState | None = None
    status: TaskStatus | None = None
    scene: SceneObjects | None = None
    acks: Acknowledgements = field(default_factory=Acknowledgements)

    def subscribe(self, session, keys: Keys) -> list:
        """Keep them from `session` (a zenoh session, or the lockstep recorder's bus)."""

        def keep(name: str):
            return lambda msg, _sample: setattr(self, name, msg)

        def keep_status(msg: TaskStatus, _sample) -> None:
            self.acks.note(msg)
            self.status = msg

        return [
            subscribe(session, keys.robot_state, RobotState, keep("state")),
            subscribe(session, keys.task_status, TaskStatus, keep_status),
            subscribe(session, keys.scene_objects, SceneObjects, keep("scene")),
        ]

    def begin(self, task_id: str) -> EpisodeStart:
        """The handshake of a start about to be sent: only an acknowledgement from now on counts."""
        self.acks.forget(task_id)
        return EpisodeStart.begin(task_id, self.acks)

    def clear(self) -> None:
        self.state = self.status = self.scene = None

    def outcome(self, task_id: str) -> tuple[str, float, str]:
        """(state, metric, reason) of the episode by the newest status; "stopped" when the operator
        finished before the sim decided, "unknown" without a status of it."""
        st = self.status
        if st is None or st.task_id != task_id:
            return "unknown", 0.0, ""
        return ("stopped" if st.state == "running" else st.state), st.metric, st.reason


@dataclass
class _Ending:
    """When the operator stops (both paths): once the sim decided the episode. After a success it
    goes on AFTER_SUCCESS_S, as a person does: a replay of the recording then has slack, not its
    last instant only."""

    task_id: str
    decided_at: float | None = None  # operator time at which the sim decided

    def over(self, st: TaskStatus | None, t: float) -> bool:
        if st is None or st.task_id != self.task_id or st.state == "running":
            return False
        self.decided_at = t if self.decided_at is None else self.decided_at
        return st.state != "succeeded" or t - self.decided_at >= AFTER_SUCCESS_S


def teleop_target(stamp_ns: int, seq: int, task: str, pose, gripper: float) -> TeleopTarget:
    """The scripted operator's leader target: `pose` a 4x4 TCP pose."""
    return TeleopTarget(
        stamp_ns=stamp_ns, seq=seq, source=f"scripted:{task}", pose=se3.matrix_to_pose(pose), gripper=gripper
    )


def controller_command(task: str, cameras: str, camera_hz: float) -> list[str]:
    return [
        sys.executable,
        "-m",
        "services.controller.cli",
        "--backend",
        "sim-inproc",
        "--teleop",
        "--task",
        task,
        "--cameras",
        cameras,
        "--camera-hz",
        str(camera_hz),
    ]


class DemoRunner:
    """Runs scripted demonstrations through a live follower and records them."""

    def __init__(self, session, keys: Keys, out: Path, task: str, flush_s: float = 0.5) -> None:
        if task not in OPERATORS:
            raise ValueError(f"no scripted operator for task {task!r} yet (scripted operators: {sorted(OPERATORS)})")
        self.session, self.keys, self.task, self.out = session, keys, task, out
        self.latest = _Latest()
        self.recorder = Recorder(session, keys, out, flush_s=flush_s)
        self.commands = MessagePublisher(session, keys.task_command, first_put_wait_s=0)
        self.targets = MessagePublisher(session, keys.teleop_target, first_put_wait_s=0, express=True)
        self._subs = self.latest.subscribe(session, keys)
        self.seq = 0

    def wait_follower(self, timeout_s: float, stop: threading.Event) -> None:
        """Until the follower publishes state and listens to teleop targets and task commands."""
        deadline = time.monotonic() + timeout_s
        while not stop.is_set():
            if self.latest.state is not None and self.targets.matched and self.commands.matched:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"no follower (compvla-controller --teleop) within {timeout_s:.0f} s")
            time.sleep(0.05)

    def run_episode(self, seed: int, stop: threading.Event, max_s: float = 90.0) -> DemoResult:
        task_id = task_id_of(self.task, seed)
        start = self.latest.begin(task_id)
        self.commands.put(
            TaskCommand(stamp_ns=time.time_ns(), command="start", task=self.task, task_id=task_id, seed=seed)
        )
        t_start = time.monotonic()
        # The scene is reset when the follower's task status reports this episode's id running;
        # the episode starts from the first state and scene stamped at or after that.
        while not stop.is_set() and not start.acknowledge(self.latest.acks):
            refused = start.refusal(self.latest.status)
            if refused is not None:
                return DemoResult(seed, "failed", 0.0, refused, 0.0)
            if time.monotonic() - t_start > 15.0:
                raise TimeoutError(f"the follower did not start episode {task_id}")
            time.sleep(0.01)
        while not stop.is_set() and not start.ready(self.latest.state, self.latest.scene):
            if time.monotonic() - t_start > 20.0:
                raise TimeoutError(f"no robot state and scene of episode {task_id} from the follower")
            time.sleep(0.005)
        first = self.latest.state
        operator = make_operator(self.task, first, np.random.default_rng(seed), self.latest.scene)
        # The operator acts on the robot's clock: a sim that runs slower than real time (a loaded
        # machine) gets the same demonstration, only slower.
        period = 1.0 / TARGET_HZ
        next_t = time.monotonic()
        ending = _Ending(task_id)
        while not stop.is_set():
            t = (self.latest.state.stamp_ns - first.stamp_ns) * 1e-9
            if ending.over(self.latest.status, t):
                break
            state = self.latest.state
            T = operator.target(t, state, self.latest.scene)
            if T is None or t > max_s:
                break
            if self.seq % 100 == 0:
                log.debug(
                    "operator",
                    extra={
                        "t": round(t, 2),
                        "phase": operator.phase,
                        "felt_n": float(state.wrench_tcp[5]),
                        "z": round(float(T[2, 3]), 4),
                        "state_age_ms": round((time.time_ns() - state.stamp_ns) / 1e6, 1),
                    },
                )
            self.seq += 1
            self.targets.put(teleop_target(time.time_ns(), self.seq, self.task, T, operator.gripper))
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(0.3)  # the last state and status of the episode reach the recorder
        state, metric, reason = self.latest.outcome(task_id)
        self.commands.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id=task_id))
        return DemoResult(seed, state, metric, reason, time.monotonic() - t_start)

    def close(self) -> None:
        undeclare(self._subs)
        self.recorder.close()
        undeclare(self.commands, self.targets)


def run_demos(
    rt,
    task: str,
    episodes: int,
    out: Path,
    seed: int = 0,
    spawn_controller: bool = True,
    cameras: str = "front,side,wrist",
    camera_hz: float = 30.0,
    child_env: dict | None = None,
) -> list[DemoResult]:
    """Record `episodes` demonstrations; progress on stderr. Returns one result per episode."""
    check_out_dir(out)
    child = None
    if spawn_controller:
        child = subprocess.Popen(controller_command(task, cameras, camera_hz), env=child_env)
    runner = DemoRunner(rt.session, rt.keys, out, task)
    results: list[DemoResult] = []
    try:
        runner.recorder.start()
        runner.wait_follower(60.0, rt.stop_event)
        rt.set_health("ok", task=task, episodes=episodes)
        for i in range(episodes):
            if rt.stop_event.is_set():
                break
            if child is not None and child.poll() is not None:
                raise RuntimeError(f"the follower (compvla-controller) exited with code {child.returncode}")
            done = finished_episode(out, task, seed + i)
            if done is not None:
                results.append(DemoResult(seed + i, "skipped", 0.0, "", 0.0, skipped=str(done)))
                print(progress_line(i + 1, episodes, results[-1], results), file=sys.stderr, flush=True)
                continue
            clear_interrupted(out, task, seed + i)
            r = runner.run_episode(seed + i, rt.stop_event)
            results.append(r)
            ok = sum(x.state == "succeeded" for x in results)
            print(progress_line(i + 1, episodes, r, results), file=sys.stderr, flush=True)
            rt.set_health("ok", task=task, episodes=episodes, done=len(results), succeeded=ok)
            time.sleep(0.5)  # the recorder finishes the episode file before the next reset
    finally:
        runner.close()
        if child is not None:
            child.terminate()
            try:
                child.wait(15)
            except subprocess.TimeoutExpired:
                child.kill()
    return results


def parse_size(text: str) -> tuple[int, int]:
    """'WxH' -> (width, height); ValueError with the expected form otherwise."""
    w, sep, h = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        size = int(w), int(h)
    except ValueError:
        raise ValueError(f"camera size {text!r}: give WIDTHxHEIGHT in pixels, e.g. 224x224") from None
    return size


def run_lockstep_demos(
    task: str,
    episodes: int,
    out: Path,
    seed: int = 0,
    cameras: tuple[str, ...] = (),
    camera_hz: float = 30.0,
    camera_size: tuple[int, int] = (224, 224),
    keys: Keys | None = None,
    progress=None,
) -> list[DemoResult]:
    """Record `episodes` demonstrations in lockstep (lockstep.py); one line per episode on
    `progress` (stderr). ValueError for bad input, OSError for an unusable OUT, before any episode."""
    from .lockstep import LockstepDemos

    progress = progress or sys.stderr
    check_out_dir(out)
    runner = LockstepDemos(task, out, keys=keys, cameras=cameras, camera_hz=camera_hz, camera_size=camera_size)
    results: list[DemoResult] = []
    try:
        for i in range(episodes):
            done = finished_episode(out, task, seed + i)
            if done is not None:
                results.append(DemoResult(seed + i, "skipped", 0.0, "", 0.0, skipped=str(done)))
            else:
                clear_interrupted(out, task, seed + i)
                results.append(runner.run_episode(seed + i))
            print(progress_line(i + 1, episodes, results[-1], results), file=progress, flush=True)
    finally:
        runner.close()
    return results
