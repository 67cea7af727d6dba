"""Leader-follower teleoperation (`compvla-recorder teleop`): the haptic law, and a leader FR3 driving a follower FR3.

The end-to-end test runs two franky-sim libfranka servers on two loopback addresses (libfranka's
ports are fixed): the follower is `compvla-controller --backend fr3 --teleop`, the leader is
`compvla-recorder teleop --emulate-hand-path line` (a scripted spring moves the leader 5 cm along
base +y, since nobody moves it by hand here). Both arms start at franky-sim's one start pose, so
they are aligned. franky-sim reports a zero external wrench (O_F_ext_hat_K), so the haptic
feedback path is exercised end to end only with zeros; its law is tested by the unit tests below.
"""

import math
import os
import subprocess
import threading
import time

import numpy as np
import pytest
from compvla_test_support import script, wait_until
from fixtures.processes import interrupt, raised_priority

from services.recorder.leader import (
    EmulatedHand,
    HandPath,
    HapticGains,
    LeaderTorque,
    PoseSlot,
    haptic_torque,
    haptic_wrench,
)
from shared import se3

# --- the haptic law ---------------------------------------------------------------------------


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def kin(kin):
    """The tests' kinematics (tests/conftest.py), at the FR3's home pose."""
    from shared.fr3 import HOME_Q

    return kin.update(np.array(HOME_Q), np.zeros(7))


def follower_pushing(R_f: np.ndarray, force_base, moment_base=(0.0, 0.0, 0.0)) -> np.ndarray:
    """The follower's wrench_tcp when it exerts force_base (base frame) on its environment."""
    return np.concatenate([R_f.T @ np.asarray(moment_base, float), R_f.T @ np.asarray(force_base, float)])


def test_haptic_wrench_renders_the_reaction_in_the_leaders_axes():
    g = HapticGains(alpha=0.5, force_deadband=0.0, moment_deadband=0.0)
    R_l = _rz(0.3)
    for R_f in (R_l, _rz(0.3 + math.pi / 2) @ se3.exp_so3(np.array([0.2, -0.1, 0.0]))):
        w = haptic_wrench(follower_pushing(R_f, (0, 0, -10.0), (0.4, 0, 0)), R_f, R_l, g)
        # In the base frame the leader renders -alpha x what the follower pushes: up, against the contact.
        assert np.allclose(R_l @ w[3:], [0.0, 0.0, 5.0])
        assert np.allclose(R_l @ w[:3], [-0.2, 0.0, 0.0])


def test_haptic_wrench_deadband_and_bounds():
    g = HapticGains()  # alpha 0.5, deadband 1 N / 0.1 Nm, bounds 20 N / 2 Nm
    R = np.eye(3)
    assert not haptic_wrench(follower_pushing(R, (0, 0, -1.5)), R, R, g).any()  # 0.75 N: sensor bias
    w = haptic_wrench(follower_pushing(R, (0, 0, -10.0)), R, R, g)
    assert np.allclose(w[3:], [0, 0, 4.0])  # 5 N less the 1 N deadband
    w = haptic_wrench(follower_pushing(R, (300.0, 0, -400.0), (50.0, 0, 0)), R, R, g)
    assert np.linalg.norm(w[3:]) == pytest.approx(20.0) and np.linalg.norm(w[:3]) == pytest.approx(2.0)
    assert np.allclose(w[3:] / 20.0, [-0.6, 0.0, 0.8])  # bounded in norm, direction kept


def test_haptic_torque_opposes_the_contact(kin):
    g = HapticGains(damping=np.zeros(7), filter_s=0.0)
    R = kin.T[:3, :3]
    law = LeaderTorque(g)
    assert law.set_wrench(follower_pushing(R, (0, 0, -10.0)), R, 0)
    for t in range(1, 50):
        tau = law.step(kin.J, R, np.zeros(7), t * 1_000_000)
    assert np.allclose(tau, haptic_torque(kin.J, law.rendered))
    # Moving the leader's TCP down (into the follower's contact) the torque does negative work...
    down = np.linalg.pinv(kin.J) @ np.concatenate([np.zeros(3), R.T @ [0, 0, -0.01]])
    assert tau @ down < 0
    # ... and it accelerates the free leader's TCP up, away from the contact (J M^-1 J^T is positive definite).
    accel = kin.J @ (kin.Minv @ tau)
    assert (R @ accel[3:])[2] > 0 and accel @ law.rendered > 0


def test_leader_torque_rate_limit_clamp_stale_and_nonfinite(kin):
    R = kin.T[:3, :3]
    ms = 1_000_000
    law = LeaderTorque(HapticGains(filter_s=0.0, damping=np.zeros(7)))
    huge = np.full(7, 100.0)
    taus = [law.step(kin.J, R, np.zeros(7), t * ms, extra=huge).copy() for t in range(40)]
    steps = np.abs(np.diff(np.vstack([np.zeros(7), taus]), axis=0))
    assert steps.max() <= 1.0 + 1e-12 and np.allclose(taus[0], 1.0)  # 1 Nm per tick from zero
    assert np.allclose(taus[-1], law.gains.tau_max)  # clamped per joint: 20 Nm (1-4), 5 Nm (5-7)
    assert law.clamps["tau_max"] > 0 and law.clamps["tau_rate"] > 0

    law = LeaderTorque(HapticGains(filter_s=0.0, damping=np.zeros(7)))
    assert law.set_wrench(follower_pushing(R, (0, 0, -10.0)), R, 0)
    for t in range(1, 60):
        law.step(kin.J, R, np.zeros(7), t * ms)
    assert np.abs(law.tau).max() > 0.5 and np.linalg.norm(law.rendered[3:]) == pytest.approx(4.0)
    # No new wrench for more than 100 ms: nothing rendered; the torque ramps out at the rate limit.
    out = [law.step(kin.J, R, np.zeros(7), (101 + t) * ms).copy() for t in range(40)]
    assert not law.rendered.any() and law.clamps["stale"] == 1 and not out[-1].any()
    assert np.abs(np.diff(np.vstack([out]), axis=0)).max() <= 1.0 + 1e-12
    # A non-finite wrench is refused; a non-finite joint state commands (ramps to) zero.
    assert not law.set_wrench(np.array([np.nan, 0, 0, 0, 0, 0]), R, 200 * ms) and law.clamps["bad_wrench"] == 1
    tau = law.step(kin.J, R, np.full(7, np.nan), 201 * ms)
    assert np.isfinite(tau).all() and law.clamps["nonfinite"] == 1


def test_joint_damping_opposes_motion(kin):
    law = LeaderTorque()
    dq = np.array([0.2, -0.1, 0.1, 0.3, -0.5, 0.5, 1.0])
    tau = law.step(kin.J, kin.T[:3, :3], dq, 0)  # no wrench yet: damping only
    assert np.allclose(tau, -law.gains.damping * dq) and tau @ dq < 0


def test_emulated_hand_paths(kin):
    line = HandPath("line")
    assert not line.offset(0.5).any() and np.allclose(line.offset(10.0), [0, 0.05, 0])
    circle = HandPath("circle")
    pts = np.array([circle.offset(t) for t in np.arange(0.0, 10.0, 0.001)])
    assert np.abs(np.diff(pts, axis=0)).max() < 1e-4  # continuous, starts where the leader is
    assert np.allclose(np.linalg.norm(pts[:, :2] - [-0.03, 0.0], axis=1)[1500:], 0.03)
    hand = EmulatedHand(line, kin.T, 0.0)
    w = hand.wrench(kin.T, np.zeros(6), 10.0)  # the TCP is 5 cm behind the path's end
    assert np.allclose(kin.T[:3, :3] @ w[3:], [0, 400 * 0.05, 0]) and np.allclose(w[:3], 0)


def test_pose_slot_round_trip():
    slot = PoseSlot()
    assert slot.read() is None
    pose = np.array([0.3, 0.0, 0.5, 0.0, 1.0, 0.0, 0.0])
    slot.write(7, 123, pose)
    tick, stamp, got = slot.read()
    assert (tick, stamp) == (7, 123) and np.array_equal(got, pose)


def test_teleop_cli_validates_its_arguments():
    from services.recorder.cli import main

    assert main(["teleop", "--leader-ip", "127.0.0.1", "--rate-hz", "50"]) == 2
    assert main(["teleop", "--leader-ip", "127.0.0.1", "--haptic-gain", "3"]) == 2


# --- leader and follower on two franky-sim servers --------------------------------------------


class Output:
    """Drains a child's stdout and stderr (a full pipe would block it) and keeps the text."""

    def __init__(self, p: subprocess.Popen, ready: str | None = None) -> None:
        self.lines: list[str] = []
        self.ready = threading.Event()
        self._marker = ready
        for stream in (p.stdout, p.stderr):
            threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)
            if self._marker and self._marker in line:
                self.ready.set()

    def text(self, n: int = 3000) -> str:
        return "".join(self.lines)[-n:]


class LoopStalled(Exception):
    """A 1 kHz loop (follower or leader) ended on libfranka's network timeout mid-run, or the
    follower's loop stopped reporting (its robot's states stopped coming)."""


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


STALL_RETRIES = 2  # a fresh-clone CI run on a 2-core host once stalled twice in a row (0.8 and 2.2 s)
# s a silent follower loop gets to report again before the run counts as stalled: a CI host once
# starved it for 0.5, 2.0 and 2.4 s on three tries in a row, each cut short as a stall.
SILENCE_GRACE_S = 10.0
GAP_S = 0.3  # s between two follower states (100 Hz): its loop was starved
# Each franky-sim tick takes 2 ms of wall time: two sims and two 1 kHz loops asked ~2.5 of the
# host's 2 cores and starved each other unevenly; at half rate they ask ~1.3.
SLOWDOWN = 2.0


def test_follower_follows_the_leader_on_two_franky_sims(procs, franky_sims):
    """The two franky-sims run at half rate (SLOWDOWN) and, with both loops, at a raised priority
    where the host permits it (`raised_priority`: an edge host runs its loops at real-time
    priority). A follower loop that falls silent (its process or its sim starved of the CPU) and
    reports again within SILENCE_GRACE_S goes on; the controller said the silence as a fault
    meanwhile. Up to STALL_RETRIES retries, on fresh sims, where a loop ended on libfranka's
    network timeout, the follower's loop stayed silent, the leader's loop never became ready, or
    the follower failed to follow after its states had stopped for a while: libfranka ends a
    motion when no robot state arrives for 1 s, a franky-sim that shares a loaded 2-core host
    with three other real-time processes can stall that long (or, seen twice, for good, with a
    loop blocked on it), and franky-sim drives a starved follower's arm on with its last torque.
    Any other end or failure, or a stall on every try, fails the test."""
    for attempt in range(STALL_RETRIES + 1):
        try:
            _leader_drives_follower(procs, franky_sims)
            return
        except LoopStalled as stalled:
            if attempt == STALL_RETRIES:
                raise
            print(f"\nrun {attempt + 1}: {stalled}; once more on fresh sims")


def _leader_drives_follower(procs, franky_sims):
    from shared.keys import Keys
    from shared.messages import ControllerStatus, RobotState, TeleopTarget
    from shared.pubsub import subscribe
    from shared.session import session_scope

    keys = Keys.for_robot()
    priority = raised_priority()
    sims = franky_sims(2, preexec_fn=priority, slowdown=SLOWDOWN)
    leader_ip, follower_ip = (sim.addr for sim in sims)

    states: list[tuple[float, RobotState]] = []
    targets: list[tuple[float, TeleopTarget]] = []
    statuses: list[ControllerStatus] = []
    silences: list[str] = []

    def faults(marker: str) -> list[str]:
        return [f for f in (statuses[-1].faults if statuses else []) if marker in f]

    def loop_ended() -> None:
        """LoopStalled (this run's processes stopped) where the follower or the leader lost its
        robot's state; a follower silence that ends within SILENCE_GRACE_S is noted in `silences`."""
        if faults("has reported nothing"):
            first = faults("has reported nothing")[0]
            wait_until(lambda: not faults("has reported nothing") or faults("NetworkException"), SILENCE_GRACE_S)
            if not faults("has reported nothing") and not faults("NetworkException"):
                silences.append(first)
        stalled = faults("NetworkException") + faults("has reported nothing")
        if leader.poll() is not None:
            stalled += [line.strip() for line in leader_out.lines if "NetworkException" in line]
        if stalled:
            stall("; ".join(stalled))

    def stall(why: str) -> None:
        """Stop this run's processes and sims; LoopStalled (the test retries on fresh sims)."""
        for p in (leader, follower):
            _stop(p)
        for sim in sims:
            sim.stop()
        load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
        raise LoopStalled(f"{why[:600]} (host load average {load})")

    with session_scope() as s:
        subs = [
            subscribe(s, keys.robot_state, RobotState, lambda m, _: states.append((time.monotonic(), m))),
            subscribe(s, keys.teleop_target, TeleopTarget, lambda m, _: targets.append((time.monotonic(), m))),
            subscribe(s, keys.controller_status, ControllerStatus, lambda m, _: statuses.append(m)),
        ]
        follower = procs.start(
            script("compvla-controller"), "--backend", "fr3", "--robot-ip", follower_ip, "--teleop", preexec_fn=priority
        )
        follower_out = Output(follower)
        assert wait_until(lambda: len(states) > 10, 60), f"no follower state: {follower_out.text()}"
        leader = procs.start(
            script("compvla-recorder"),
            "teleop",
            "--leader-ip",
            leader_ip,
            "--emulate-hand-path",
            "line",
            "--leader-gripper",
            preexec_fn=priority,
        )
        leader_out = Output(leader)
        started = wait_until(lambda: len(targets) > 10, 60)
        if not started and "no answer from the leader's loop process" in leader_out.text():
            # the leader's sim stalled before its first state (seen once on a loaded CI host)
            stall(f"the leader's loop never became ready: {leader_out.text(600)}")
        assert started, f"no teleop target: {leader_out.text()}"
        t_first = targets[0][0]
        p_target0 = targets[0][1].pose[:3].copy()
        p_follow0 = states[-1][1].tcp_pose[:3].copy()
        assert np.linalg.norm(p_target0 - p_follow0) < 0.005  # franky-sim starts both arms at one pose

        def moved(poses) -> float:
            return float(np.linalg.norm(poses[-1][1].pose[:3] - p_target0))

        # The emulated hand: 1 s still, then 5 cm along +y in 3 s (robot time: the sims run slower).
        ok = wait_until(lambda: moved(targets) > 0.04, 40)
        loop_ended()
        assert ok, f"the leader moved {moved(targets) * 100:.1f} cm: {leader_out.text()}"

        def settled() -> bool:
            tgt = targets[-1][1].pose[:3]
            return np.linalg.norm(states[-1][1].tcp_pose[:3] - tgt) < 0.01 and moved(targets) > 0.045

        wait_until(settled, 20)
        time.sleep(1.0)
        loop_ended()
        # The follower kept streaming its state while the leader moved (its loop did not end).
        assert states[-1][0] > t_first + 1.0, (
            f"the follower's state stopped {time.monotonic() - states[-1][0]:.1f} s ago; last status "
            f"{statuses[-1] if statuses else None}; follower: {follower_out.text()}"
        )
        target_end, state_end, status_end = targets[-1][1], states[-1][1], statuses[-1]
        n_targets, t_last = len(targets), targets[-1][0]

        interrupt(leader)
        # The follower holds once the targets stop (100 ms of its robot time: slower than wall time here).
        wait_until(lambda: statuses[-1].mode == "hold", 10)
        status_after = statuses[-1]
        for sub in subs:
            sub.undeclare()

    d_leader = target_end.pose[:3] - p_target0
    d_follower = state_end.tcp_pose[:3] - p_follow0
    final_err = float(np.linalg.norm(state_end.tcp_pose[:3] - target_end.pose[:3]))
    # Tracking error while moving: each follower state against the newest target received before it.
    t_tgt = np.array([t for t, _ in targets])
    p_tgt = np.array([m.pose[:3] for _, m in targets])
    errs = []
    for t, st in states:
        i = np.searchsorted(t_tgt, t) - 1
        if i >= 0 and t <= t_last:
            errs.append(np.linalg.norm(st.tcp_pose[:3] - p_tgt[i]))
    errs = np.array(errs)
    # The follower's states stopped coming for a while: its loop (or this process) was starved.
    gaps = [f"{dt:.1f} s" for dt in np.diff([t for t, _ in states]) if dt > GAP_S]
    rate = (n_targets - 1) / max(t_last - t_first, 1e-9)
    seqs = np.array([m.seq for _, m in targets])
    print(
        f"\nleader moved {np.linalg.norm(d_leader) * 1e3:.1f} mm, follower {np.linalg.norm(d_follower) * 1e3:.1f} mm; "
        f"follower-target error max {errs.max() * 1e3:.1f} mm, mean {errs.mean() * 1e3:.1f} mm, final "
        f"{final_err * 1e3:.1f} mm; targets {rate:.0f} Hz; follower period p99 {status_end.period_p99_us:.0f} us; "
        f"follower state gaps: {gaps or 'none'}; silences gone on: {silences or 'none'}"
    )
    print("".join(line for line in leader_out.lines if "leader stopped" in line or "warn" in line))

    def assert_followed() -> None:
        """The follower followed the leader, and both ended cleanly."""
        assert np.linalg.norm(d_leader) > 0.02 and np.linalg.norm(d_follower) > 0.02
        cos = float(d_leader @ d_follower / (np.linalg.norm(d_leader) * np.linalg.norm(d_follower)))
        assert cos > 0.95, (
            f"leader moved {d_leader}, follower {d_follower}; follower statuses: "
            f"{sorted({(st.mode, *st.faults) for st in statuses})}, last {status_end}; follower: {follower_out.text()}"
        )
        assert d_leader[1] > 0.02  # the line runs along base +y
        assert final_err < 0.015, f"final follower-target error {final_err * 1e3:.1f} mm"
        # while moving the follower trails the newest target by its lag: 15-47 mm seen on 2 cores
        assert errs.max() < 0.06, f"follower-target error while moving {errs.max() * 1e3:.1f} mm"
        assert np.all(np.diff(seqs) > 0) and {m.source for _, m in targets} == {f"leader:{leader_ip}"}
        # A stream, not a speed target: two franky-sims, the leader and the follower share the host's
        # cores, and a loaded 2-core host delivers ~150 of the 500 Hz asked for.
        assert rate > 50.0, rate
        assert abs(target_end.gripper - 0.04) < 0.005  # the leader's hand, as franky-sim starts it
        assert status_end.mode == "tracking" and not status_end.faults, status_end
        assert leader.returncode == 0, leader_out.text()
        assert "leader stopped" in leader_out.text() and "Traceback" not in leader_out.text()
        assert status_after.mode == "hold" and not status_after.faults, status_after
        assert follower.poll() is None, follower_out.text()

    try:
        assert_followed()
    except AssertionError as failed:
        if not gaps:
            raise
        # franky-sim drives on with the last torque while the loop is starved (an FR3 would stop
        # on a communication reflex), and the follower refuses a target that far: a host stall.
        stall(f"the follower's states stopped for {', '.join(gaps)}, and then: {failed}")


def test_leader_renders_the_followers_contact_wrench_on_franky_sim(procs, franky_sims):
    """franky-sim's follower reports no wrench, so the test stands in for the follower: it publishes
    RobotStates whose wrench_tcp says the follower pushes 10 N along base +x, in a follower TCP frame
    turned 90 deg about base z from the leader's (a frame mix-up would push the leader along y)."""
    from shared.keys import Keys
    from shared.messages import RobotState, TeleopTarget
    from shared.pubsub import MessagePublisher, subscribe
    from shared.session import session_scope

    keys = Keys.for_robot()
    addr = franky_sims().addr
    targets: list[np.ndarray] = []
    with session_scope() as s:
        sub = subscribe(s, keys.teleop_target, TeleopTarget, lambda m, _: targets.append(m.pose.copy()))
        leader = procs.start(script("compvla-recorder"), "teleop", "--leader-ip", addr, "--rate-hz", "500")
        out = Output(leader)
        assert wait_until(lambda: len(targets) > 10, 60), f"no teleop target: {out.text()}"
        time.sleep(0.3)
        p0 = targets[-1][:3].copy()
        assert np.linalg.norm(targets[-1][:3] - targets[-50][:3]) < 1e-3  # no wrench: the leader stays put
        R_f = _rz(math.pi / 2) @ se3.quat_to_rot(targets[-1][3:])
        pose_f = np.concatenate([p0, se3.rot_to_quat(R_f)])
        state = RobotState(
            stamp_ns=time.time_ns(),
            q=np.zeros(7),
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp_pose=pose_f,
            tcp_twist=np.zeros(6),
            wrench_tcp=follower_pushing(R_f, (10.0, 0.0, 0.0)),
        )
        pub = MessagePublisher(s, keys.robot_state, first_put_wait_s=5.0)
        t0 = time.monotonic()
        # 100 Hz, as the follower publishes, until the leader has given way by 1 cm (0.5 s of wall
        # time where franky-sim keeps real time; its physics slows down with the host's load)
        while time.monotonic() - t0 < 15.0 and np.linalg.norm(targets[-1][:3] - p0) < 0.01:
            pub.put(state)
            time.sleep(0.01)
        time.sleep(1.5)  # the wrench is stale after 100 ms: the torque ramps out, damping stops the arm
        p1 = targets[-1][:3].copy()
        time.sleep(0.5)
        p2 = targets[-1][:3].copy()
        interrupt(leader)
        sub.undeclare()
        pub.close()
    d = p1 - p0
    print(f"\nhaptic push: the leader moved {d * 1e3} mm, then {np.linalg.norm(p2 - p1) * 1e3:.2f} mm in 0.5 s")
    assert d[0] < -0.01 and abs(d[1]) < 0.2 * abs(d[0]), d  # away from the follower's contact, along -x
    assert np.linalg.norm(p2 - p1) < 0.002  # stale wrench: no more haptic torque
    assert leader.returncode == 0, out.text()
