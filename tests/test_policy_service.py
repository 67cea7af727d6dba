"""The inference service over zenoh with real sessions: observations in ->
valid MotionChunks out with the right stamps; incomplete and stale observations refused with the
reason visible; the scripted path without torch."""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest
from compvla_test_support import wait_until
from fixtures.messages import robot_state as fixture_state
from fixtures.processes import block_imports_prelude

from shared import se3
from shared.codec import decode
from shared.messages import (
    CameraFrame,
    MotionChunk,
    RobotState,
    SceneObjects,
    ServiceHealth,
    TaskCommand,
    TaskStatus,
)
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

CAMERAS = ["front", "side"]
INSTRUCTION = "erase the whiteboard"


def robot_state(stamp_ns: int, i: int) -> RobotState:
    # TCP pointing down, moving slowly in x so that each state is distinct.
    return fixture_state(stamp_ns, tcp_pose=(0.4 + 1e-4 * i, 0.0, 0.3, 0.0, 1.0, 0.0, 0.0))


class Observations:
    """Publishes RobotState at 50 Hz and camera frames at 10 Hz from a thread; `stale` shifts the
    state stamps 2 s into the past, `cameras` picks which cameras publish."""

    def __init__(self, session, keys, size: tuple[int, int]) -> None:
        self.keys, self.size = keys, size
        self.state_pub = MessagePublisher(session, keys.robot_state, first_put_wait_s=0)
        self.cam_pubs = {c: MessagePublisher(session, keys.camera(c), first_put_wait_s=0) for c in CAMERAS}
        self.cameras: list[str] = []
        self.scene_pub = MessagePublisher(session, keys.scene_objects, first_put_wait_s=0)
        self.scene: SceneObjects | None = None  # republished at 10 Hz with a fresh stamp when set
        self.stale = False
        self.states: dict[int, RobotState] = {}
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        h, w = self.size
        i = 0
        while not self.stop.wait(0.02):
            stamp = time.time_ns() - (2_000_000_000 if self.stale else 0)
            st = robot_state(stamp, i)
            self.states[stamp] = st
            self.state_pub.put(st)
            if i % 5 == 0:
                if self.scene is not None:
                    self.scene_pub.put(self.scene.model_copy(update={"stamp_ns": time.time_ns()}))
                for cam in list(self.cameras):
                    img = rng.integers(0, 255, size=(h, w, 3), dtype=np.uint8)
                    self.cam_pubs[cam].put(CameraFrame(stamp_ns=time.time_ns(), name=cam, width=w, height=h, data=img))
            i += 1

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for pub in (self.state_pub, self.scene_pub, *self.cam_pubs.values()):
            pub.close()


def health(session, keys, service="policy") -> ServiceHealth | None:
    for reply in session.get(keys.health(service), timeout=2.0):
        if reply.ok is not None:
            return decode(reply.ok.payload.to_bytes(), ServiceHealth)
    return None


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch = pytest.importorskip("torch")
    pytest.importorskip("lerobot")
    from services.policy.compvla import CompVLAConfig, CompVLAPolicy, make_compvla_pre_post_processors

    path = tmp_path_factory.mktemp("compvla_tiny")
    cfg = CompVLAConfig.tiny(device="cpu").default_features(CAMERAS)
    # Statistics in SI-like units: small twists, stiffness around 300, displacement around 1 cm.
    action_mean = np.concatenate([np.zeros(6), [0.04], np.full(6, 300.0), np.full(6, 0.01), np.zeros(7)])
    action_std = np.concatenate([np.full(6, 0.02), [0.01], np.full(6, 50.0), np.full(6, 0.005), np.full(7, 0.5)])
    stats = {
        "observation.state": {"mean": np.zeros(13), "std": np.ones(13)},
        "action": {"mean": action_mean, "std": action_std},
    }
    torch.manual_seed(0)
    policy = CompVLAPolicy(cfg, dataset_stats=stats)
    pre, post = make_compvla_pre_post_processors(cfg, stats)
    policy.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path, cfg.image_resolution


def test_compvla_service_observations_in_chunks_out(procs, tiny_checkpoint):
    path, size = tiny_checkpoint
    settings = settings_from_env()
    keys = settings.keys
    chunks: list[MotionChunk] = []
    statuses: list[TaskStatus] = []
    service = procs.python(
        "-m", "services.policy.cli", "serve", "--policy", f"compvla:{path}", "--max-obs-age", "0.5", "--device", "cpu"
    )
    with session_scope(settings) as session:
        subs = [
            subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _: chunks.append(m)),
            subscribe(
                session, keys.task_status, TaskStatus, lambda m, _: statuses.append(m) if m.source == "policy" else None
            ),
        ]
        obs = Observations(session, keys, size)
        try:
            commands = MessagePublisher(session, keys.task_command, first_put_wait_s=0)
            # The service subscribes to commands after loading and warming up the model.
            assert commands.wait_for_subscriber(120), service.stderr.read() if service.poll() is not None else ""
            commands.put(
                TaskCommand(
                    stamp_ns=time.time_ns(), command="start", task_id="ep1", task="erase", instruction=INSTRUCTION
                )
            )
            # The test plays the scene's owner too: it confirms the task runs, and until then the
            # policy waits (states from before a reset would plan from the last episode's end).
            assert wait_until(lambda: any("waiting for the scene" in s.reason for s in statuses), timeout=20)
            scene = MessagePublisher(session, keys.task_status, first_put_wait_s=0)
            scene.put(TaskStatus(stamp_ns=time.time_ns(), task_id="ep1", task="erase", state="running", source="sim"))

            # 1. States but no camera frames: incomplete, refused with the reason.
            def reason_has(text):
                return any(text in s.reason for s in statuses)

            assert wait_until(lambda: reason_has("no frame from camera"), timeout=20), [s.reason for s in statuses]
            assert not chunks
            assert wait_until(
                lambda: (
                    (h := health(session, keys)) is not None
                    and h.state == "degraded"
                    and "incomplete observation" in h.detail["reason"]
                ),
                timeout=10,
            )
            h = health(session, keys)
            assert h.detail["device"] == "cpu" and h.detail["warmup_ms"] > 0

            # 2. Complete, fresh observations: valid chunks stamped with a published state.
            obs.cameras = list(CAMERAS)
            assert wait_until(lambda: len(chunks) >= 3, timeout=30), [s.reason for s in statuses[-3:]]
            for c in chunks[:3]:
                assert c.obs_stamp_ns in obs.states, "obs_stamp_ns must be the stamp of a published RobotState"
                state = obs.states[c.obs_stamp_ns]
                np.testing.assert_allclose(c.start_pose, state.tcp_pose, atol=1e-12)
                assert (c.T, c.dt, c.task_id, c.policy) == (25, 0.1, "ep1", f"compvla:{path.name}")
                assert c.stamp_ns >= c.obs_stamp_ns
                poses = se3.integrate_body_twists(se3.pose_to_matrix(c.start_pose), c.twists, c.dt)
                np.testing.assert_allclose(c.poses[:, :3], poses[:, :3, 3], atol=1e-9)
                assert (c.stiffness >= 0).all() and np.isfinite(c.displacement).all()
            assert [c.seq for c in chunks[:3]] == [0, 1, 2]

            def healthy():
                h = health(session, keys)
                return h is not None and h.state == "ok" and h.detail["chunks"] >= 3

            assert wait_until(healthy, timeout=5)
            h = health(session, keys)
            assert h.detail["latency_p50_ms"] > 0
            assert h.detail["latency_p99_ms"] >= h.detail["latency_p50_ms"]
            assert 0 <= h.detail["obs_age_p50_ms"] < 500

            # 3. Stale states (stamped 2 s ago): refused, no further chunks.
            obs.stale = True
            assert wait_until(lambda: reason_has("stale observation: RobotState"), timeout=10)
            time.sleep(0.3)  # a chunk in flight may still land
            n = len(chunks)
            time.sleep(0.5)
            assert len(chunks) == n
            assert wait_until(lambda: (h := health(session, keys)) is not None and h.state == "degraded", timeout=5)
            assert "stale observation" in health(session, keys).detail["reason"]

            # 4. Stop: no chunks, status stopped.
            obs.stale = False
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id="ep1", task="erase"))
            assert wait_until(lambda: statuses[-1].state == "stopped", timeout=5)
        finally:
            obs.close()
            for sub in subs:
                sub.undeclare()
    assert service.poll() is None, service.stderr.read()


@pytest.fixture(scope="module")
def tiny_pi0_checkpoint(tiny_checkpoint, tmp_path_factory):
    """The pi0 baseline (CompVLAConfig variant="pi0") of the tiny CompVLA's sizes and statistics."""
    pytest.importorskip("torch")
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from services.policy.compvla import CompVLAConfig, CompVLAPolicy

    src, _ = tiny_checkpoint
    compvla = CompVLAPolicy.from_pretrained(src)
    cfg = CompVLAConfig.tiny(device="cpu", variant="pi0").default_features(CAMERAS)
    pi0 = CompVLAPolicy(cfg)
    pi0.load_state_dict(compvla.state_dict(), strict=False)  # its own tensors, the statistics included
    pre, post = make_pre_post_processors(PreTrainedConfig.from_pretrained(src), pretrained_path=str(src))
    path = tmp_path_factory.mktemp("pi0_tiny")
    pi0.save_pretrained(path)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path, cfg.image_resolution


def test_pi0_baseline_service_chunks_are_motion_executed_stiff(procs, tiny_pi0_checkpoint):
    """`serve --policy pi0:DIR`: the pi0 baseline's chunks, stamped like CompVLA's, with stiff position
    control's gains (ablations.POSITION_K, the FR3's impedance limits) and no virtual displacement."""
    from services.policy.ablations import POSITION_K

    path, size = tiny_pi0_checkpoint
    settings = settings_from_env()
    keys = settings.keys
    chunks: list[MotionChunk] = []
    service = procs.python(
        "-m", "services.policy.cli", "serve", "--policy", f"pi0:{path}", "--device", "cpu",
        "--task", "erase", "--instruction", INSTRUCTION,
    )  # fmt: skip
    with session_scope(settings) as session:
        sub = subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _: chunks.append(m))
        obs = Observations(session, keys, size)
        obs.cameras = list(CAMERAS)
        try:
            assert wait_until(lambda: len(chunks) >= 2, timeout=120), (
                service.stderr.read() if service.poll() is not None else "no chunks"
            )
            for c in chunks[:2]:
                assert c.policy == f"pi0:{path.name}" and c.T == 25 and c.dt == 0.1
                assert c.obs_stamp_ns in obs.states
                np.testing.assert_allclose(c.start_pose, obs.states[c.obs_stamp_ns].tcp_pose, atol=1e-12)
                np.testing.assert_array_equal(c.stiffness, np.tile(POSITION_K, (25, 1)))
                np.testing.assert_array_equal(c.displacement, np.zeros((25, 6)))
                poses = se3.integrate_body_twists(se3.pose_to_matrix(c.start_pose), c.twists, c.dt)
                np.testing.assert_allclose(c.poses[:, :3], poses[:, :3, 3], atol=1e-9)
            h = health(session, keys)
            assert h is not None and h.detail["policy"] == "pi0"
        finally:
            obs.close()
            sub.undeclare()
    assert service.poll() is None, service.stderr.read()


BLOCK_TORCH = block_imports_prelude("scripted policy") + (
    "sys.argv = ['compvla-policy', 'serve', '--policy', 'scripted']\n"
    "runpy.run_module('services.policy.cli', run_name='__main__')\n"
)


def erase_scene() -> SceneObjects:
    """The erase scene's objects as the sim shows them (the scripted erase plans from the board)."""
    pytest.importorskip("mujoco")
    from services.sim.env import SimEnv

    env = SimEnv("erase", 0, cameras=())
    try:
        return env.scene()
    finally:
        env.close()


@contextmanager
def scripted_erase_service(procs):
    """The scripted policy service (torch unimportable) seeing the erase scene, once it takes task
    commands: yields (session, keys, commands, obs, chunks, statuses), statuses being the
    policy's own; the service must still run at the end."""
    settings = settings_from_env()
    keys = settings.keys
    service = procs.python("-c", BLOCK_TORCH)
    statuses: list[TaskStatus] = []
    chunks: list[MotionChunk] = []
    with session_scope(settings) as session:
        subs = [
            subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _: chunks.append(m)),
            subscribe(
                session, keys.task_status, TaskStatus, lambda m, _: statuses.append(m) if m.source == "policy" else None
            ),
        ]
        obs = Observations(session, keys, (8, 8))
        obs.scene = erase_scene()
        try:
            commands = MessagePublisher(session, keys.task_command, first_put_wait_s=0)
            assert commands.wait_for_subscriber(30), service.stderr.read() if service.poll() is not None else ""
            yield session, keys, commands, obs, chunks, statuses
        finally:
            obs.close()
            for sub in subs:
                sub.undeclare()
    assert service.poll() is None, service.stderr.read()


def test_scripted_service_without_torch(procs):
    """The scripted path imports no torch; a task without a script is answered with a clear status;
    erase gets chunks from the observed pose."""
    with scripted_erase_service(procs) as (session, keys, commands, obs, chunks, statuses):
        commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="p1", task="juggle"))
        assert wait_until(lambda: any(s.state == "failed" for s in statuses), timeout=10)
        failed = next(s for s in statuses if s.state == "failed")
        assert failed.task_id == "p1" and "no scripted policy for task 'juggle' yet" in failed.reason
        assert not chunks

        commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="e1", task="erase"))
        scene = MessagePublisher(session, keys.task_status, first_put_wait_s=0)
        scene.put(TaskStatus(stamp_ns=time.time_ns(), task_id="e1", task="erase", state="running", source="sim"))
        assert wait_until(lambda: len(chunks) >= 2, timeout=10)
        c = chunks[0]
        assert c.obs_stamp_ns in obs.states and c.task_id == "e1" and c.policy == "scripted:erase"
        np.testing.assert_allclose(c.start_pose, obs.states[c.obs_stamp_ns].tcp_pose, atol=1e-9)


def test_policy_runs_only_episodes_the_controller_acknowledged(procs):
    """A start that no controller takes (one restarting missed it) gets no chunk and fails, naming
    the task, within the acknowledgement timeout; an acknowledged one runs, and a stop naming
    another task leaves it running."""
    with scripted_erase_service(procs) as (session, keys, commands, obs, chunks, statuses):
        scene = MessagePublisher(session, keys.task_status, first_put_wait_s=0)
        try:
            t0 = time.monotonic()
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="u1", task="erase"))
            assert wait_until(lambda: any(s.task_id == "u1" and s.state == "running" for s in statuses), 5)
            assert wait_until(lambda: any(s.task_id == "u1" and s.state == "failed" for s in statuses), 10)
            failed = next(s for s in statuses if s.task_id == "u1" and s.state == "failed")
            assert "not acknowledged" in failed.reason and "u1" in failed.reason, failed
            assert 2.5 < time.monotonic() - t0 < 6.0
            assert not chunks  # it never ran

            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="a1", task="erase"))
            scene.put(TaskStatus(stamp_ns=time.time_ns(), task_id="a1", task="erase", state="running", source="sim"))
            assert wait_until(lambda: len(chunks) >= 2, timeout=10), statuses[-1]
            assert {c.task_id for c in chunks} == {"a1"}
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id="u1", task="erase"))
            n = len(chunks)
            assert wait_until(lambda: len(chunks) >= n + 5, timeout=10), "a stop for another task ended the episode"
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id="a1", task="erase"))
            assert wait_until(lambda: statuses[-1].state == "stopped", timeout=5)
            time.sleep(0.3)
            n = len(chunks)
            time.sleep(0.5)
            assert len(chunks) == n

            # The sim's acknowledgement overtakes the start, stamped at its reset (here 0.6 s
            # ahead of the states in flight): the episode plans only from states and scene
            # objects stamped after it, never from the last ones before the reset.
            reset_ns = time.time_ns() + 600_000_000
            scene.put(TaskStatus(stamp_ns=reset_ns, task_id="b1", task="erase", state="running", source="sim"))
            time.sleep(0.2)
            commands.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task_id="b1", task="erase"))
            assert wait_until(lambda: sum(c.task_id == "b1" for c in chunks) >= 2, timeout=10), statuses[-1]
            first = min(c.obs_stamp_ns for c in chunks if c.task_id == "b1")
            assert first >= reset_ns, f"planned from a state {(reset_ns - first) / 1e6:.0f} ms before the reset"
        finally:
            scene.close()
