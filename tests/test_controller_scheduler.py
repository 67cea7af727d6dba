"""Chunk scheduler: knot timing, latency alignment, blended switches, staleness, ordering."""

import numpy as np
import pytest
from fixtures.chunks import chunk_of_twists

from services.controller.scheduler import ChunkScheduler
from shared import se3

MS = 1_000_000
DT = 0.1
T0 = np.eye(4)
T0[:3, :3] = se3.exp_so3(np.array([np.pi, 0.0, 0.0]))  # TCP pointing down
T0[:3, 3] = [0.3, 0.0, 0.5]


def make_chunk(seq, obs_ns, start=T0, twist=(0.0, 0.0, 0.2, 0.1, 0.0, 0.0), k0=200.0, k_step=10.0, T=25, d_z=0.01):
    twists = np.tile(np.asarray(twist, float), (T, 1))
    twists[:, 0] += 0.05 * np.sin(np.arange(T))  # not a single screw: segments differ
    k = np.array([[30, 30, 30, k0 + k_step * i, 500, 500] for i in range(T)], float)
    d = np.array([[0, 0, 0, 0, 0, d_z * (1 + i / T)] for i in range(T)], float)
    return chunk_of_twists(seq, obs_ns, start, twists, dt=DT, k=k, d=d, gripper=np.linspace(0.08, 0.0, T))


def pos_step(A, B):
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3]))


def rot_step(A, B):
    return float(np.linalg.norm(se3.log_so3(A[:3, :3].T @ B[:3, :3])))


def test_knots_are_reproduced_at_their_times():
    c = make_chunk(0, 1000 * MS)
    s = ChunkScheduler()
    assert s.offer(c, c.obs_stamp_ns) is None
    r = s.sample(c.obs_stamp_ns)
    assert np.allclose(r.pose, se3.pose_to_matrix(c.start_pose))
    assert np.allclose(r.stiffness, c.stiffness[0]) and np.allclose(r.displacement, c.displacement[0])
    for i in range(c.T):
        r = s.sample(c.obs_stamp_ns + (i + 1) * 100 * MS)
        assert np.allclose(r.pose, se3.pose_to_matrix(c.poses[i]), atol=1e-12)
        assert np.allclose(r.stiffness, c.stiffness[i])
        assert np.allclose(r.displacement, c.displacement[i])
        assert r.gripper == pytest.approx(c.gripper[i])


def test_between_knots_geodesic_pose_linear_gains_and_the_segment_twist():
    c = make_chunk(0, 1000 * MS)
    s = ChunkScheduler()
    s.offer(c, c.obs_stamp_ns)
    r = s.sample(c.obs_stamp_ns + 530 * MS)  # 30% into step 5
    K5, K6 = se3.pose_to_matrix(c.poses[4]), se3.pose_to_matrix(c.poses[5])
    assert np.allclose(r.pose, se3.interpolate_pose(K5, K6, 0.3), atol=1e-12)
    assert np.allclose(r.pose, K5 @ se3.exp_se3(c.twists[5] * 0.3 * DT), atol=1e-9)  # exact screw
    assert np.allclose(r.twist, c.twists[5])
    assert np.allclose(r.stiffness, 0.7 * c.stiffness[4] + 0.3 * c.stiffness[5])
    assert r.step == pytest.approx(5.3)


def test_a_late_chunk_starts_mid_way():
    c = make_chunk(0, 1000 * MS)
    s = ChunkScheduler()
    now = c.obs_stamp_ns + 350 * MS  # inference and transport took 350 ms
    assert s.offer(c, now) is None
    r = s.sample(now)
    assert r.step == pytest.approx(3.5)
    K3, K4 = se3.pose_to_matrix(c.poses[2]), se3.pose_to_matrix(c.poses[3])
    assert np.allclose(r.pose, se3.interpolate_pose(K3, K4, 0.5), atol=1e-12)


def test_stale_after_the_horizon_and_stale_chunks_are_refused():
    c = make_chunk(0, 1000 * MS)
    s = ChunkScheduler()
    s.offer(c, c.obs_stamp_ns)
    end = c.obs_stamp_ns + 25 * 100 * MS
    assert s.sample(end) is not None
    assert s.sample(end + 1 * MS) is None
    assert "stale" in s.reason
    late = make_chunk(1, 1000 * MS + 50 * MS)
    assert "stale" in s.offer(late, late.obs_stamp_ns + 3000 * MS)


def test_no_chunk_no_reference():
    s = ChunkScheduler()
    assert s.sample(0) is None and s.reason == "no chunk"


def test_older_or_repeated_chunks_are_rejected():
    s = ChunkScheduler()
    now = 2000 * MS
    assert s.offer(make_chunk(5, 1900 * MS), now) is None
    assert s.offer(make_chunk(5, 1900 * MS), now) is not None  # the same again
    assert s.offer(make_chunk(4, 1900 * MS), now) is not None  # lower seq, same observation
    assert s.offer(make_chunk(9, 1800 * MS), now) is not None  # older observation
    assert s.seq == 5
    assert s.offer(make_chunk(6, 1900 * MS), now) is None  # same observation, newer seq
    assert s.offer(make_chunk(0, 1950 * MS), now) is None  # restarted policy, newer observation
    assert s.seq == 0


def run_ticks(s, t0, n):
    return [s.sample(t0 + i * MS) for i in range(n)]


def max_steps(refs):
    dp = max(pos_step(a.pose, b.pose) for a, b in zip(refs, refs[1:], strict=False))
    dr = max(rot_step(a.pose, b.pose) for a, b in zip(refs, refs[1:], strict=False))
    dk = max(np.abs(a.stiffness - b.stiffness).max() for a, b in zip(refs, refs[1:], strict=False))
    dd = max(np.abs(a.displacement - b.displacement).max() for a, b in zip(refs, refs[1:], strict=False))
    return dp, dr, dk, dd


def test_switching_chunks_blends_without_a_jump():
    s = ChunkScheduler(blend_s=0.1)
    a = make_chunk(0, 1000 * MS)
    s.offer(a, a.obs_stamp_ns)
    before = run_ticks(s, 1000 * MS, 301)
    # The next chunk observed at 1.2 s saw the arm 2 cm and 0.1 rad off the old plan, and asks for
    # k = 1500 N/m instead of ~200.
    off = se3.exp_se3(np.array([0.1, 0.0, 0.0, 0.02, 0.0, 0.0]))
    b = make_chunk(1, 1200 * MS, start=se3.pose_to_matrix(a.poses[1]) @ off, k0=1500.0)
    switch = 1300 * MS
    assert s.offer(b, switch) is None
    after = run_ticks(s, switch + MS, 300)
    refs = before + after
    dp, dr, dk, dd = max_steps(refs)
    # motion alone: ~0.1 m/s and 0.2 rad/s, i.e. 0.1 mm and 0.2 mrad per ms; the blend adds
    # 2 cm / 100 ms and 0.1 rad / 100 ms, and (1500 - 200) N/m / 100 ms on k.
    assert dp < 0.1e-3 + 0.25e-3 and dr < 0.25e-3 + 1.1e-3
    assert dk < 15.0
    assert dd < 1e-4
    # without the blend the reference would have jumped by the full offset
    unblended = ChunkScheduler(blend_s=0.0)
    unblended.offer(b, switch)
    assert pos_step(before[-1].pose, unblended.sample(switch + MS).pose) > 0.015
    # after the blend it is exactly the new chunk
    r = s.sample(switch + 150 * MS)
    assert r.blend == 1.0 and np.allclose(r.pose, unblended.sample(switch + 150 * MS).pose)


def test_switching_during_a_blend_stays_continuous():
    s = ChunkScheduler(blend_s=0.1)
    a = make_chunk(0, 1000 * MS)
    s.offer(a, 1000 * MS)
    refs = run_ticks(s, 1000 * MS, 100)
    for j, dz in enumerate((0.02, -0.02, 0.03)):
        start = se3.pose_to_matrix(a.poses[j]) @ se3.exp_se3(np.array([0, 0, 0, 0, dz, 0.0]))
        c = make_chunk(1 + j, (1100 + 30 * j) * MS, start=start, k0=200.0 + 600 * (j % 2))
        now = (1100 + 30 * j) * MS + 100 * MS  # every 30 ms, inside the previous blend
        assert s.offer(c, now) is None
        refs += run_ticks(s, now + MS, 30)
    dp, dr, dk, dd = max_steps(refs)
    assert dp < 1.5e-3  # 3 cm / 100 ms at most, plus motion
    assert dk < 10.0


def test_blended_twist_is_the_rate_of_the_blended_pose():
    s = ChunkScheduler(blend_s=0.1)
    a = make_chunk(0, 1000 * MS)
    s.offer(a, 1000 * MS)
    s.sample(1100 * MS)
    b = make_chunk(1, 1100 * MS, start=se3.pose_to_matrix(a.poses[0]) @ se3.exp_se3(np.array([0.1, 0, 0, 0, 0.02, 0])))
    s.offer(b, 1100 * MS)
    for t in (1120 * MS, 1150 * MS, 1190 * MS):
        r0, r1 = s.sample(t), s.sample(t + 10_000)  # 10 us apart
        numeric = se3.log_se3(se3.inverse(r0.pose) @ r1.pose) / 1e-5
        assert r0.blend < 1.0
        assert np.allclose(r0.twist, numeric, atol=1e-4)


def test_chunk_from_the_future_rests_at_its_start():
    s = ChunkScheduler()
    c = make_chunk(0, 1000 * MS)
    s.offer(c, 990 * MS)
    r = s.sample(995 * MS)
    assert np.allclose(r.pose, se3.pose_to_matrix(c.start_pose)) and np.allclose(r.twist, 0.0)
