"""The compiled tick (`tick_compiled.edge_tick`) against the Python forms (`GICGains(compiled=False)`).

The whole tick after the kinematics is compared, not the law alone: the scheduler's sample and
blend, the safety layer (clamps, filter, |k d| bound, energy tank, hold, speed damping and its
press bound), the law with its nullspace, Coriolis and feed-forward terms, the torque limits and
the rate limit. The inputs are recorded from real episodes in lockstep with the in-process sim
(the scripted policy on all four tasks; the d-clamp streams of `safety_scenarios`, where every
bound acts): each tick's (q, dq, t) and each chunk offered. Both forms replay them open loop,
each with its own state, and must agree to 1e-9 Nm on every tick, and in mode, clamp counts,
faults and the tank.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

pytest.importorskip("mujoco")

from services.controller.core import EdgeController
from services.controller.gic import GICGains
from services.controller.safety import SafetyLimits
from services.controller.scheduler import ChunkPlan
from shared.fr3 import Q_MAX_DATASHEET

TASKS = ("erase", "pivot", "cup_dispense", "pick_place")
EPISODE_S = 1.5
TOL = 1e-9  # Nm


def _recording(ctrl: EdgeController, events: list) -> None:
    """Record what the loop hands the controller: ("step", q, dq, t, coriolis) and ("chunk", chunk, t)."""
    step, offer = ctrl.step, ctrl.offer_chunk

    def recorded_step(q, dq, t_ns, coriolis=None):
        c = None if coriolis is None else np.array(coriolis, dtype=float)
        events.append(("step", np.array(q, dtype=float), np.array(dq, dtype=float), t_ns, c))
        return step(q, dq, t_ns, coriolis)

    def recorded_offer(chunk, now_ns):
        if isinstance(chunk, ChunkPlan):
            events.append(("chunk", chunk.chunk, now_ns))
        elif not isinstance(chunk, str):
            events.append(("chunk", chunk, now_ns))
        return offer(chunk, now_ns)

    ctrl.step, ctrl.offer_chunk = recorded_step, recorded_offer


def record_episodes() -> dict[str, list]:
    import safety_scenarios

    from services.cli.eval import EpisodeRunner
    from services.policy.scripted import ScriptedBackend

    out = {}
    runner = EpisodeRunner(ScriptedBackend(), "scripted", max_seconds=EPISODE_S)
    for task in TASKS:
        events: list = []
        runner.controller = EdgeController()
        _recording(runner.controller, events)
        runner.run(task, 0)
        out[task] = events

    saved = safety_scenarios.make_rig

    def recording_rig(*a, **kw):
        env, loop = saved(*a, **kw)
        _recording(loop.controller, events)
        return env, loop

    for name, walk in (("clamp_stream", 0.0), ("walked_stream", 0.02)):
        events = []
        safety_scenarios.make_rig = recording_rig
        try:
            safety_scenarios.clamp_stream(walk_m=walk, seconds=4.0, hold_contact_s=0.3)
        finally:
            safety_scenarios.make_rig = saved
        out[name] = events
    return out


@pytest.fixture(scope="module")
def episodes() -> dict[str, list]:
    return record_episodes()


def replay(events: list, gains: GICGains, with_fault: bool = False, limits: SafetyLimits | None = None) -> Counter:
    """Both forms through the same events; returns what acted (for coverage)."""
    compiled = EdgeController(gains=dataclasses.replace(gains, compiled=True), limits=limits)
    oracle = EdgeController(gains=dataclasses.replace(gains, compiled=False), limits=limits)
    seen: Counter = Counter()
    n = 0
    for ev in events:
        if ev[0] == "chunk":
            _, chunk, t = ev
            assert compiled.offer_chunk(chunk, t) == oracle.offer_chunk(chunk, t)
            continue
        _, q, dq, t, c = ev
        a, b = compiled.step(q, dq, t, c), oracle.step(q, dq, t, c)
        where = f"tick {n}, {gains}"
        np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=TOL, err_msg=where)
        np.testing.assert_allclose(a.wrench, b.wrench, rtol=0, atol=1e-8, err_msg=where)
        assert a.mode == b.mode and a.gripper == pytest.approx(b.gripper, abs=1e-12), where
        assert (a.reference is None) == (b.reference is None), where
        if a.reference is not None:
            ra, rb = a.reference, b.reference
            np.testing.assert_allclose(ra.pose, rb.pose, rtol=0, atol=1e-12, err_msg=where)
            for f in ("twist", "stiffness", "displacement"):
                np.testing.assert_allclose(getattr(ra, f), getattr(rb, f), rtol=1e-12, atol=1e-12, err_msg=where)
            assert (ra.seq, ra.step, ra.blend) == pytest.approx((rb.seq, rb.step, rb.blend), abs=1e-12), where
            assert ra.speed == pytest.approx(rb.speed, abs=1e-12), where
        seen[a.mode] += 1
        n += 1
    if with_fault:  # a joint at its limit latches a fault (the Python forms name it); both ramp down alike
        q_bad = q.copy()
        q_bad[3] = Q_MAX_DATASHEET[3]
        for i in range(40):
            qq = q_bad if i < 5 else q
            a, b = compiled.step(qq, dq, t + (i + 1) * 1_000_000), oracle.step(qq, dq, t + (i + 1) * 1_000_000)
            np.testing.assert_allclose(a.tau, b.tau, rtol=0, atol=TOL)
            assert a.mode == b.mode == "fault"
        assert compiled.safety.faults == oracle.safety.faults and compiled.safety.faults
        seen["fault"] += 40
    cs, os_ = compiled.safety, oracle.safety
    assert cs.clamps == os_.clamps, (cs.clamps, os_.clamps)
    assert cs.faults == os_.faults
    assert cs.energy_j == pytest.approx(os_.energy_j, abs=1e-9)
    assert cs.energy_drawn_j == pytest.approx(os_.energy_drawn_j, abs=1e-9)
    seen.update(cs.clamps)
    seen["ticks"] = n
    return seen


@pytest.mark.parametrize("damping", ["critical", "unit-mass"])
def test_compiled_tick_equals_the_python_forms_on_recorded_episodes(episodes, damping):
    gains = GICGains(damping=damping)
    for task in TASKS:
        seen = replay(episodes[task], gains, with_fault=task == "pivot")
        assert seen["ticks"] >= 300 and seen["tracking"] >= 200, (task, seen)  # a few hundred ticks at least
    seen = Counter()
    for name in ("clamp_stream", "walked_stream"):
        seen += replay(episodes[name], gains)
    # The streams reach the safety layer's and the law's bounds: the comparison covers their branches.
    for kind in ("force", "d_pos", "energy_tank", "press_force", "target_distance", "drift_tcp_speed"):
        assert seen[kind] > 20, (kind, seen)
    assert seen["tau_rate"] > 5, seen
    assert seen["hold"] > 100, seen


def test_feedforward_coriolis_off_and_no_tank_agree(episodes):
    replay(episodes["pick_place"], GICGains(feedforward=True, coriolis=False))
    replay(episodes["walked_stream"], GICGains(twist_filter_s=0.0), limits=SafetyLimits(energy_tank=False))
