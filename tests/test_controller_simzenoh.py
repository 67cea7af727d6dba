"""The `sim` backend: the controller closing the loop on `compvla-sim` over zenoh.

The sim runs in its own process; the backend and the loop run here. A scripted policy sends a
chunk every 100 ms of sim time (T = 25, dt = 0.1 s) from the TCP pose the sim reports (its own FK,
independent of the controller's pinocchio model): hold, then a 3 cm move along base y over 1 s
(smoothstep), then hold. The sim compensates gravity and, like the FR3's torque interface, has no
joint friction, so the tracking tolerance is that of test_controller_sim.
"""

import signal
import time

import numpy as np
import pytest
from compvla_test_support import chunk_towards, script, wait_until

pytest.importorskip("mujoco")

from services.controller.core import EdgeController  # noqa: E402
from services.controller.loop import ControlLoop  # noqa: E402
from services.controller.simzenoh import SimZenohBackend  # noqa: E402
from shared import chunks, se3  # noqa: E402
from shared.keys import Keys  # noqa: E402
from shared.session import session_scope  # noqa: E402

KEYS = Keys.for_robot()
DT = 0.1
HOLD_S, MOVE_S, SETTLE_S, DIST = 0.3, 1.0, 0.7, 0.03


def start_sim(procs, clock):
    sim = procs.start(script("compvla-sim"), "--task", "erase", "--clock", clock, "--cameras", "")
    return sim


def wait_alive(session, sim):
    def ready():
        return [r for r in session.liveliness().get(KEYS.alive("sim"), timeout=0.5) if r.ok]

    assert wait_until(ready, 60), sim.stderr.read() if sim.poll() is not None else "sim not alive"


def run_move(loop: ControlLoop, backend: SimZenohBackend, ticks_for):
    """Run hold + move + settle; returns (t_ns, tcp positions, torques, desired positions, t_move)."""
    P0 = se3.pose_to_matrix(backend.state().tcp_pose)
    t0 = backend.now_ns()
    t_move = t0 + int(HOLD_S * 1e9)

    def desired(t_ns: int) -> np.ndarray:
        P = P0.copy()
        P[1, 3] += DIST * chunks.smoothstep((t_ns - t_move) / (MOVE_S * 1e9))
        return P

    end_ns = t_move + int((MOVE_S + SETTLE_S) * 1e9)
    ts, pos, taus, want = [], [], [], []
    seq, next_chunk = 0, t0
    while backend.now_ns() < end_ns and len(ts) < ticks_for:
        now = backend.now_ns()
        if now >= next_chunk:
            loop.offer_chunk(chunk_towards(seq, now, se3.pose_to_matrix(backend.state().tcp_pose), desired))
            seq += 1
            next_chunk = now + int(DT * 1e9)
        out = loop.tick()
        state = backend.state()
        ts.append(state.stamp_ns)
        pos.append(state.tcp_pose[:3].copy())
        want.append(desired(state.stamp_ns)[:3, 3])
        taus.append(out.tau)
    return np.array(ts), np.array(pos), np.array(taus), np.array(want), t_move, end_ns, P0


def test_sim_backend_lockstep_tracks_a_move(procs):
    sim = start_sim(procs, "lockstep")
    with session_scope() as s:
        wait_alive(s, sim)
        # What is under test is lockstep's one step per tick, not the 20 ms deadline, which a loaded
        # host can miss (a missed reply holds that tick on the last state and shifts the stamps).
        backend = SimZenohBackend(s, KEYS, clock="lockstep", deadline_s=1.0)
        loop = ControlLoop(backend, EdgeController(), clock="lockstep")
        t_wall = time.monotonic()
        ts, pos, taus, want, t_move, end_ns, P0 = run_move(loop, backend, ticks_for=5000)
        wall = time.monotonic() - t_wall
        backend.close()
    assert ts[-1] >= end_ns  # the whole sequence ran
    assert np.all(np.diff(ts) == 1_000_000)  # lockstep: exactly one 1 ms step per tick, none lost
    assert backend.misses == 0
    steps = np.abs(np.diff(np.vstack([np.zeros(7), taus]), axis=0)).max()
    err = np.linalg.norm(pos - want, axis=1)
    moving = (ts >= t_move) & (ts <= t_move + int(MOVE_S * 1e9))
    final = ts >= end_ns - int(0.2e9)
    print(
        f"\nsim over zenoh (lockstep): {len(ts)} ticks in {wall:.2f} s ({wall / len(ts) * 1e6:.0f} us per exchange), "
        f"tracking error max {err[moving].max() * 1e3:.2f} mm during the move, final {err[final].max() * 1e3:.2f} mm, "
        f"max torque step {steps:.3f} Nm, misses {backend.misses}"
    )
    assert steps <= 1.0 + 1e-9
    assert not loop.controller.safety.faults
    assert np.linalg.norm(pos[-1] - P0[:3, 3]) > 0.02
    assert err[moving].max() < 0.008
    assert err[final].max() < 0.003
    sim.send_signal(signal.SIGTERM)
    _, err_text = sim.communicate(timeout=20)
    assert sim.returncode == 0, err_text


def test_sim_backend_realtime_holds_smoothly(procs):
    sim = start_sim(procs, "realtime")
    with session_scope() as s:
        wait_alive(s, sim)
        backend = SimZenohBackend(s, KEYS, clock="realtime")
        taus = []
        loop = ControlLoop(backend, EdgeController(), clock="realtime", on_tick=lambda lp, r, out: taus.append(out.tau))
        P0 = se3.pose_to_matrix(backend.state().tcp_pose)
        loop.run(max_ticks=1500)
        P1 = se3.pose_to_matrix(backend.state().tcp_pose)
        st = loop.stats()
        backend.close()
    steps = np.abs(np.diff(np.vstack([np.zeros(7), np.array(taus)]), axis=0)).max()
    print(
        f"\nsim over zenoh (realtime): period p50 {st.period_p50_us:.0f} us p99 {st.period_p99_us:.0f} us, "
        f"stale-state misses {backend.misses}/{st.ticks}, drift {np.linalg.norm(P1[:3, 3] - P0[:3, 3]) * 1e3:.2f} mm"
    )
    assert steps <= 1.0 + 1e-9
    assert not loop.controller.safety.faults, loop.controller.safety.faults
    assert np.linalg.norm(P1[:3, 3] - P0[:3, 3]) < 0.003
    assert backend.misses < 0.5 * st.ticks  # the 1 kHz state stream arrives (on 2 shared cores, not every ms)


def test_a_step_reply_later_than_the_deadline_holds_the_tick_and_counts_a_miss():
    """A sim stand-in on the real zenoh session answers `…/sim/step` late once: that tick keeps
    the last state (zero-order hold) and counts a miss; the next reply is taken as it comes."""
    import threading

    from shared.codec import decode, encode
    from shared.messages import JointTorqueCommand, RobotState

    delays = {3: 0.3}  # the 3rd step query: answered after 300 ms, past the 50 ms deadline
    refusals = {5: "sim/step needs --clock lockstep"}  # the 5th: the sim's own error reply
    answered = []

    def on_step(query):
        cmd = decode(query.payload.to_bytes(), JointTorqueCommand)
        n = len(answered) + 1
        answered.append(cmd.seq)

        def reply():
            if n in refusals:
                return query.reply_err(refusals[n].encode())
            time.sleep(delays.get(n, 0.0))
            state = RobotState(
                stamp_ns=10**12 + n * 1_000_000,
                q=np.zeros(7),
                dq=np.zeros(7),
                tau_measured=np.zeros(7),
                tcp_pose=[0.5, 0, 0.2, 1, 0, 0, 0],
                tcp_twist=np.zeros(6),
                wrench_tcp=np.zeros(6),
                gripper_width=0.04,
                mode="test",
            )
            query.reply(KEYS.sim("step"), encode(state))

        threading.Thread(target=reply).start()  # the reply comes from elsewhere, as the sim's physics thread's

    with session_scope() as s:
        queryable = s.declare_queryable(KEYS.sim("step"), on_step)
        try:
            backend = SimZenohBackend(s, KEYS, clock="lockstep", deadline_s=0.05)  # step 1: the connect
            stamps = [backend.now_ns()]
            for _ in range(3):  # steps 2, 3 (late), 4
                backend.write(np.zeros(7), 0.04)
                stamps.append(backend.now_ns())
            assert backend.error() is None  # one late reply is not a fault
            backend.write(np.zeros(7), 0.04)  # step 5: refused by the sim
        finally:
            queryable.undeclare()
    ms = [(t - 10**12) // 1_000_000 for t in stamps]
    assert ms == [1, 2, 2, 4]  # the late step held the tick on step 2's state; step 4's came next
    assert backend.misses == 2 and backend.exchanges == 4
    assert backend.error() == "sim: sim/step needs --clock lockstep"  # the sim's own error is one
