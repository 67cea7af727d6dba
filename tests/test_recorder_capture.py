"""compvla-recorder record: episodes from task commands, MCAP content, and crash safety under SIGKILL."""

import signal
import time
from contextlib import contextmanager

from compvla_test_support import PUBLISHER, script, wait_until
from mcap.reader import make_reader

from shared.codec import decode
from shared.keys import Keys
from shared.messages import RobotState, TaskCommand, TaskStatus
from shared.pubsub import MessagePublisher
from shared.session import session_scope

KEYS = Keys.for_robot()


def read_episode(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        msgs = [(ch.topic, msg) for _, ch, msg in reader.iter_messages()]
    return meta, msgs


def recorder_alive(s):
    return [r for r in s.liveliness().get(KEYS.alive("recorder"), timeout=0.5) if r.ok]


@contextmanager
def recording(procs, out):
    """`compvla-recorder record --out OUT` and a 100 Hz RobotState publisher: yields (recorder,
    session, task command publisher) once the recorder is alive; the publisher stops after."""
    rec = procs.start(script("compvla-recorder"), "record", "--out", str(out))
    pub = procs.python(PUBLISHER, "--rate", "100", "--seconds", "60")
    with session_scope() as s:
        assert wait_until(lambda: recorder_alive(s), 30)
        yield rec, s, MessagePublisher(s, KEYS.task_command, first_put_wait_s=5)
    pub.terminate()


def test_episode_from_task_commands(procs, tmp_path):
    with recording(procs, tmp_path) as (rec, s, cmd):
        status = MessagePublisher(s, KEYS.task_status, first_put_wait_s=5)
        episode = dict(task="erase", task_id="ep7", instruction="erase the whiteboard")
        cmd.put(TaskCommand(stamp_ns=time.time_ns(), command="start", **episode))
        time.sleep(2.0)
        status.put(TaskStatus(stamp_ns=time.time_ns(), state="succeeded", metric=0.75, **episode))
        time.sleep(0.3)
        cmd.put(TaskCommand(stamp_ns=time.time_ns(), command="stop", task_id="ep7"))
        assert wait_until(lambda: list(tmp_path.glob("*.mcap")), 10)
    rec.send_signal(signal.SIGTERM)
    _, err = rec.communicate(timeout=20)
    assert rec.returncode == 0, err
    [path] = list(tmp_path.glob("*.mcap"))
    assert "erase" in path.name and "ep7" in path.name
    meta, msgs = read_episode(path)
    ep = meta["episode"]
    assert ep["outcome"] == "succeeded" and ep["metric"] == "0.7500" and ep["instruction"] == "erase the whiteboard"
    states = [decode(m.data, RobotState) for topic, m in msgs if topic == KEYS.robot_state]
    assert 150 <= len(states) <= 260  # ~2.3 s at 100 Hz, nothing resampled
    assert all(m.publish_time > 0 for _, m in msgs)
    assert [int(st.q[0]) for st in states] == sorted(int(st.q[0]) for st in states)  # in order, as published


def test_sigkill_keeps_finished_episodes_and_the_partial_one_is_repaired(procs, tmp_path):
    with recording(procs, tmp_path) as (rec, _, cmd):
        cmd.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task="erase", task_id="first"))
        time.sleep(1.0)
        cmd.put(TaskCommand(stamp_ns=time.time_ns(), command="stop"))
        assert wait_until(lambda: list(tmp_path.glob("*first*.mcap")), 10)
        cmd.put(TaskCommand(stamp_ns=time.time_ns(), command="start", task="erase", task_id="second"))
        time.sleep(3.0)
        killed_at = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.communicate(timeout=10)
    [first] = list(tmp_path.glob("*first*.mcap"))
    meta, msgs = read_episode(first)  # intact: summary and metadata readable
    assert meta["episode"]["messages"] == str(len(msgs)) and len(msgs) > 50
    [partial] = list(tmp_path.glob("*second*.mcap.partial"))
    # A restarted recorder repairs the partial file before it records anything else.
    out = procs.start(script("compvla-recorder"), "repair", str(tmp_path)).communicate(timeout=60)[0]
    assert "repaired" in out
    assert not partial.exists()
    [second] = list(tmp_path.glob("*second*.mcap"))
    meta, msgs = read_episode(second)
    assert meta["episode"]["outcome"] == "interrupted" and meta["episode"]["repaired"] == "true"
    last = max(m.log_time for _, m in msgs)
    assert (killed_at - last) / 1e9 < 1.0  # at most the last second was lost
    listing = procs.start(script("compvla-recorder"), "list", str(tmp_path)).communicate(timeout=30)[0]
    assert "outcome=interrupted" in listing and listing.count(".mcap") == 2


def test_empty_partial_is_discarded_with_a_message(procs, tmp_path):
    (tmp_path / "x.mcap.partial").write_bytes(b"\x89MCAP0\r\n garbage")
    out = procs.start(script("compvla-recorder"), "repair", str(tmp_path)).communicate(timeout=60)[0]
    assert "discarded" in out and not (tmp_path / "x.mcap.partial").exists()
