"""The compiled GIC law (`gic_compiled`) against its numpy oracle (`gic.GICController`, compiled=False).

States and references are recorded from real episodes in lockstep with the in-process sim: the
scripted policy on all four tasks, and the d-clamp streams of `safety_scenarios` (still and
walked), where the press bound, the wrench bound and the target-distance bound act. Both law
forms then replay the same ticks, each with its own filter state, under every damping form with
the Coriolis term on and off.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("mujoco")

from services.controller import gic_compiled, numba_cache
from services.controller.gic import GICController, GICGains, law_params, spring_potential
from services.controller.safety import SafetyLimits
from shared.kinematics import FR3Kinematics

TASKS = ("erase", "pivot", "cup_dispense", "pick_place")
EPISODE_S = 1.5
TOL = 1e-9  # Nm, N


@dataclasses.dataclass
class Tick:
    q: np.ndarray
    dq: np.ndarray
    pose: np.ndarray
    twist: np.ndarray
    stiffness: np.ndarray
    displacement: np.ndarray


def _record(ticks: list[Tick], controller) -> None:
    ref = controller.last_reference
    if ref is not None:
        kin = controller.kinematics
        ticks.append(
            Tick(
                kin.q.copy(),
                kin.dq.copy(),
                ref.pose.copy(),
                ref.twist.copy(),
                ref.stiffness.copy(),
                ref.displacement.copy(),
            )
        )


def record_episodes() -> dict[str, list[Tick]]:
    """Per tick (q, dq) and the reference the law tracked, as the safety layer handed it over."""
    from safety_scenarios import clamp_stream

    from services.cli.eval import EpisodeRunner
    from services.policy.scripted import ScriptedBackend

    out = {}
    runner = EpisodeRunner(ScriptedBackend(), "scripted", max_seconds=EPISODE_S)
    for task in TASKS:
        ticks: list[Tick] = []
        runner.run(task, 0, on_tick=lambda env, loop, o, ticks=ticks: _record(ticks, loop.controller))
        out[task] = ticks[::3]  # a few hundred ticks per task, 3 ms apart
    for name, walk in (("clamp_stream", 0.0), ("walked_stream", 0.02)):
        ticks = []
        clamp_stream(
            walk_m=walk, seconds=4.0, hold_contact_s=0.3, on_tick=lambda loop, t=ticks: _record(t, loop.controller)
        )
        out[name] = ticks[::2]
    return out


@pytest.fixture(scope="module")
def episodes() -> dict[str, list[Tick]]:
    return record_episodes()


def _bounds():
    L = SafetyLimits()
    return (L.target_pos_max, L.target_rot_max), (L.moment_max, L.force_max)


def _counting(oracle: GICController, hits: Counter) -> None:
    """Count the ticks where the oracle's press and wrench bounds act."""
    press, wrench = oracle._press_within_bound, oracle._wrench_within_bound

    def counted_press(*a):
        X, hit = press(*a)
        hits["press"] += hit
        return X, hit

    def counted_wrench(*a):
        hit = wrench(*a)
        hits["wrench"] += hit
        return hit

    oracle._press_within_bound, oracle._wrench_within_bound = counted_press, counted_wrench


def replay(ticks: list[Tick], gains: GICGains, hits: Counter) -> None:
    error_bound, force_bound = _bounds()
    kin = FR3Kinematics()
    kin.with_coriolis = gains.coriolis
    compiled = GICController(dataclasses.replace(gains, compiled=True), error_bound, force_bound)
    oracle = GICController(dataclasses.replace(gains, compiled=False), error_bound, force_bound)
    _counting(oracle, hits)
    for n, t in enumerate(ticks):
        kin.update(t.q, t.dq)
        ref = SimpleNamespace(pose=t.pose, twist=t.twist, stiffness=t.stiffness, displacement=t.displacement)
        tau_c, F_c, dc = compiled.compute_torque(kin, ref, 1e-3)
        tau_o, F_o, do = oracle.compute_torque(kin, ref, 1e-3)
        where = f"tick {n} of {len(ticks)}, {gains.damping}, coriolis {gains.coriolis}"
        np.testing.assert_allclose(tau_c, tau_o, rtol=0, atol=TOL, err_msg=where)
        np.testing.assert_allclose(F_c, F_o, rtol=0, atol=TOL, err_msg=where)
        np.testing.assert_allclose(dc.pose_error, do.pose_error, rtol=0, atol=1e-12, err_msg=where)
        np.testing.assert_allclose(dc.twist_error, do.twist_error, rtol=0, atol=1e-12, err_msg=where)
        np.testing.assert_allclose(dc.damping, do.damping, rtol=1e-12, atol=1e-9, err_msg=where)
        np.testing.assert_allclose(dc.Lambda, do.Lambda, rtol=1e-10, atol=1e-10, err_msg=where)
        np.testing.assert_allclose(dc.tau_null, do.tau_null, rtol=0, atol=TOL, err_msg=where)
        assert abs(dc.dissipation - do.dissipation) <= 1e-9 * max(1.0, abs(do.dissipation)), where
        assert (dc.bounded, dc.pressed) == (do.bounded, do.pressed), where
        assert (dc.tau_dyn is None) == (do.tau_dyn is None), where
        hits["ticks"] += 1
        hits["bounded"] += do.bounded
        hits["pressed"] += do.pressed
        hits["displaced"] += bool(np.any(t.displacement != 0.0))


@pytest.mark.parametrize("damping", ["critical", "unit-mass"])
@pytest.mark.parametrize("coriolis", [True, False])
def test_compiled_law_equals_the_oracle_on_recorded_episodes(episodes, damping, coriolis):
    gains = GICGains(damping=damping, coriolis=coriolis)
    for task in TASKS:
        hits: Counter = Counter()
        replay(episodes[task], gains, hits)
        assert hits["ticks"] >= 400, (task, hits)  # the episode ran with a reference throughout
    hits = Counter()
    for name in ("clamp_stream", "walked_stream"):
        replay(episodes[name], gains, hits)
    # The streams reach every bound of the law, so the comparison covers their branches.
    assert hits["press"] > 20 and hits["wrench"] > 20 and hits["bounded"] > 20, hits


def test_feedforward_and_filter_off_agree(episodes):
    gains = GICGains(feedforward=True, twist_filter_s=0.0)
    replay(episodes["pick_place"][::3], gains, Counter())
    replay(episodes["walked_stream"][::3], dataclasses.replace(gains, twist_filter_s=0.02), Counter())


def test_compiled_spring_potential_equals_the_oracle(episodes):
    """The energy tank's potential: compiled (safety layer) and numpy forms."""
    error_bound, _ = _bounds()
    params = law_params(error_bound)
    kin = FR3Kinematics()
    n = 0
    for name in ("walked_stream", "erase"):
        for t in episodes[name][::20]:
            kin.update(t.q, t.dq)
            got = gic_compiled.spring_potential(kin.T, t.pose, t.stiffness, t.displacement, params)
            want = spring_potential(kin.T, t.pose, t.stiffness, t.displacement, error_bound)
            assert abs(got - want) <= 1e-12 * max(1.0, want), (name, got, want)
            n += 1
    assert n > 50


def test_negative_stiffness_is_refused_by_both_forms(episodes):
    t = episodes["erase"][-1]
    kin = FR3Kinematics().update(t.q, t.dq)
    k = t.stiffness.copy()
    k[4] = -1.0
    ref = SimpleNamespace(pose=t.pose, twist=t.twist, stiffness=k, displacement=t.displacement)
    for compiled in (True, False):
        with pytest.raises(ValueError):  # the oracle: math.sqrt of it, the compiled law: its own check
            GICController(GICGains(compiled=compiled)).compute_torque(kin, ref)


def test_the_law_accepts_read_only_and_strided_inputs(episodes):
    """Chunks decoded from messages are read-only and a reference may be a view: no recompiling,
    no copies needed."""
    t = episodes["pivot"][-1]
    kin = FR3Kinematics().update(t.q, t.dq)
    fortran = np.asfortranarray(t.pose)
    twist = np.repeat(t.twist, 2)[::2]
    for a in (fortran, twist):
        a.setflags(write=False)
    ref = SimpleNamespace(pose=fortran, twist=twist, stiffness=t.stiffness, displacement=t.displacement)
    plain = SimpleNamespace(pose=t.pose, twist=t.twist, stiffness=t.stiffness, displacement=t.displacement)
    tau, F, _ = GICController().compute_torque(kin, ref)
    tau0, F0, _ = GICController().compute_torque(kin, plain)
    assert np.array_equal(tau, tau0) and np.array_equal(F, F0)
    assert len(gic_compiled.gic_tick.signatures) == 1


def test_cache_dir_falls_back_when_the_package_is_read_only(tmp_path, monkeypatch):
    pkg, home = tmp_path / "pkg", tmp_path / "home"
    pkg.mkdir()
    home.mkdir()
    env = {"XDG_CACHE_HOME": str(home)}
    assert numba_cache.cache_dir(str(pkg), env) is None  # writable: numba's own __pycache__
    assert numba_cache.cache_dir(str(pkg), {"NUMBA_CACHE_DIR": "/x", **env}) is None
    writable = numba_cache._writable
    monkeypatch.setattr(numba_cache, "_writable", lambda p: not p.startswith(str(pkg)) and writable(p))
    got = numba_cache.cache_dir(str(pkg), env)
    assert got == os.path.join(str(home), "compvla", "numba") and os.path.isdir(got)
    # No writable home either (a service user): a per-user directory in the temp dir.
    monkeypatch.setattr(numba_cache, "_writable", lambda p: not p.startswith((str(pkg), str(home))) and writable(p))
    got = numba_cache.cache_dir(str(pkg), env)
    assert got is not None and got.startswith(tempfile.gettempdir()) and os.access(got, os.W_OK)
