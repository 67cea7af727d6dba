"""Serve-time ablations (paper Sec. 5.3): the pure functions on a backend's PlannedChunk, and
`compvla-policy serve --ablation` publishing chunks with the ablated compliance over zenoh."""

from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
from compvla_test_support import script, stream_states, wait_until

from services.controller.safety import SafetyLimits
from services.policy import ablations
from services.policy.plans import WipePlan
from shared import se3
from shared.episode import PlannedChunk
from shared.messages import MotionChunk, SceneObjects
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

DOWN = np.diag([1.0, -1.0, -1.0])


def plan_output(t_s: float = 3.0) -> PlannedChunk:
    """The erase plan's chunk t_s into an episode over a level board (pressing: d > 0 along TCP z)."""
    from shared.episode import Observation
    from shared.messages import RobotState, SceneObjects

    def obs(t: float) -> Observation:
        z7 = np.zeros(7)
        pose = se3.matrix_to_pose(np.block([[DOWN, np.array([[0.45], [0.0], [0.08]])], [np.zeros((1, 3)), 1.0]]))
        state = RobotState(
            stamp_ns=int(t * 1e9),
            q=z7,
            dq=z7,
            tau_measured=z7,
            tcp_pose=pose,
            tcp_twist=np.zeros(6),
            wrench_tcp=np.zeros(6),
            gripper_width=0.04,
            mode="test",
        )
        board = SceneObjects(
            stamp_ns=int(t * 1e9),
            count=1,
            names=["board"],
            poses=np.array([[0.55, 0.0, 0.025, 1.0, 0, 0, 0]]),
            sizes=np.array([[0.16, 0.11, 0.005]]),
        )
        return Observation(state, {}, "", "erase", 0.0, board)

    plan = WipePlan.start(obs(0.0))
    return plan.chunk(obs(t_s))


def test_each_ablation_replaces_only_the_compliance_channels():
    out = plan_output()
    assert np.abs(out.displacement).max() > 0.01
    frozen = {
        k: np.array(getattr(out, k), copy=True) for k in ("start", "twists", "gripper", "stiffness", "displacement")
    }
    none = ablations.apply("none", out)
    np.testing.assert_array_equal(none.stiffness, out.stiffness)
    np.testing.assert_array_equal(none.displacement, out.displacement)

    nv = ablations.apply("no_virtual", out)
    np.testing.assert_array_equal(nv.stiffness, out.stiffness)
    assert nv.displacement.shape == (25, 6)
    assert np.linalg.norm(nv.displacement[:, 3:], axis=1).max() <= ablations.NO_VIRTUAL_NORM * (1 + 1e-9)

    fk = ablations.apply("fixed_k", out)
    np.testing.assert_array_equal(fk.stiffness, np.tile([30.0, 30.0, 30.0, 500.0, 500.0, 500.0], (25, 1)))
    np.testing.assert_array_equal(fk.displacement, out.displacement)

    pos = ablations.apply("position", out)
    assert not pos.displacement.any()
    np.testing.assert_array_equal(pos.stiffness, np.tile(ablations.POSITION_K, (25, 1)))

    fkf = ablations.apply("fixed_k_force", out)
    np.testing.assert_array_equal(fkf.stiffness, fk.stiffness)
    for res in (none, nv, fk, pos, fkf):
        assert isinstance(res, PlannedChunk)
        for key in ("start", "twists", "gripper"):
            np.testing.assert_array_equal(getattr(res, key), getattr(out, key))  # the motion is never touched
        assert res.dt == out.dt
    for key, value in frozen.items():  # and the backend's own chunk is left as it was
        np.testing.assert_array_equal(getattr(out, key), value)


def test_no_virtual_keeps_the_soft_axis_on_the_contact_normal_and_presses_with_nothing():
    """The predicted frame (soft along d, here the board normal, TCP z) survives the ablation;
    only the displacement goes (zeroing d put the soft axis on TCP x)."""
    from shared.compliance import stiffness_and_damping

    # An oblique contact normal too, and a rotational d, so the frame is not a TCP axis by chance.
    oblique = np.tile([0.0, 0.2, 0.1, 0.01, -0.02, 0.03], (25, 1))
    out = plan_output().replace(displacement=oblique)
    nv = ablations.apply("no_virtual", out)
    for i in (0, 12, 24):
        k, d = out.stiffness[i], out.displacement[i]
        K, _ = stiffness_and_damping(k, nv.displacement[i])
        n_p, n_r = d[3:] / np.linalg.norm(d[3:]), d[:3] / np.linalg.norm(d[:3])
        np.testing.assert_allclose(K[3:, 3:] @ n_p, k[3] * n_p, atol=1e-9)  # soft along the predicted normal
        np.testing.assert_allclose(K[:3, :3] @ n_r, k[0] * n_r, atol=1e-9)
        np.testing.assert_allclose(K, stiffness_and_damping(k, d)[0], atol=1e-9)  # the very same K
        spring = K @ nv.displacement[i]
        assert np.linalg.norm(spring[3:]) < 0.01 and np.linalg.norm(spring[:3]) < 0.001  # N, Nm: no pressing
    # Where nothing was predicted there is no direction: d stays zero.
    free = out.replace(displacement=np.zeros((25, 6)))
    assert not ablations.apply("no_virtual", free).displacement.any()


def test_fixed_k_keeps_d_and_fixed_k_force_keeps_the_force():
    out = plan_output()
    k_soft = out.stiffness[-1, 3]
    d = out.displacement[-1, 3:]
    fk, fkf = ablations.apply("fixed_k", out), ablations.apply("fixed_k_force", out)
    force = k_soft * np.linalg.norm(d)
    assert ablations.FIXED_K[3] * np.linalg.norm(fk.displacement[-1, 3:]) == pytest.approx(
        force * ablations.FIXED_K[3] / k_soft
    )  # the pressing force scales by k_fixed / k_predicted
    assert ablations.FIXED_K[3] * np.linalg.norm(fkf.displacement[-1, 3:]) == pytest.approx(force)
    np.testing.assert_allclose(
        fkf.displacement[-1, 3:] / np.linalg.norm(fkf.displacement[-1, 3:]), d / np.linalg.norm(d)
    )


def test_fixed_k_with_d_kept_is_at_least_as_stiff_as_every_label_in_every_direction():
    """Why Table 3's `fixed_k` fails by pressing too hard and never by losing contact: the labels
    keep k_max off the contact axis and k_low <= k_max on it, and the fixed K is k_max everywhere,
    so K_fixed - K_label is positive semidefinite. With d kept, the fixed spring pushes at least
    as hard at every pose error, and k_max / k_low times harder along d."""
    from services.recorder.labels import compliance_labels
    from shared.compliance import stiffness_and_damping

    rng = np.random.default_rng(7)
    directions = rng.normal(size=(200, 6))
    magnitudes = rng.uniform(0.0, 40.0, size=(200, 1)) * [[0.15] * 3 + [1.0] * 3]  # Nm, N: below f_min to the clip
    k, d = compliance_labels(directions / np.linalg.norm(directions, axis=1, keepdims=True) * magnitudes)
    K_fixed = np.diag(ablations.FIXED_K)
    ratios = []
    for ki, di in zip(k, d, strict=True):
        K_label, _ = stiffness_and_damping(ki, di)
        assert np.linalg.eigvalsh(K_fixed - K_label).min() > -1e-9
        push_label, push_fixed = K_label[3:, 3:] @ di[3:], K_fixed[3:, 3:] @ di[3:]
        assert np.linalg.norm(push_fixed) >= np.linalg.norm(push_label) - 1e-9
        ratios.append(np.linalg.norm(push_fixed) / max(np.linalg.norm(push_label), 1e-12))
    # Above the rule's f_max (15 N) the contact axis is at k_min = 200 N/m: 2.5x the push.
    assert max(ratios) == pytest.approx(ablations.FIXED_K[3] / 200.0)


def test_position_stiffness_is_the_stiffest_the_safety_layer_passes():
    limits = SafetyLimits()
    np.testing.assert_array_equal(ablations.POSITION_K, limits.k_max)
    assert (ablations.POSITION_K > 5 * ablations.FIXED_K).all()


def test_unknown_ablation_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown ablation 'stiff'; valid ablations: none, no_virtual, position"):
        ablations.apply("stiff", plan_output())
    r = subprocess.run(
        [script("compvla-policy"), "serve", "--policy", "scripted", "--ablation", "stiff"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "invalid choice: 'stiff'" in r.stderr, r.stderr


def test_served_chunks_carry_the_ablation(procs):
    """`compvla-policy serve --policy scripted --task erase --ablation position`: stiff, no virtual displacement."""
    settings = settings_from_env()
    keys = settings.keys
    service = procs.start(
        script("compvla-policy"), "serve", "--policy", "scripted", "--task", "erase", "--ablation", "position"
    )
    chunks: list[MotionChunk] = []
    stop = threading.Event()
    with session_scope(settings) as session:
        sub = subscribe(session, keys.policy_chunk, MotionChunk, lambda m, _: chunks.append(m))
        pub = MessagePublisher(session, keys.robot_state, first_put_wait_s=0)
        scene_pub = MessagePublisher(session, keys.scene_objects, first_put_wait_s=0)
        pose = se3.matrix_to_pose(np.block([[DOWN, np.array([[0.45], [0.0], [0.08]])], [np.zeros((1, 3)), 1.0]]))

        def board() -> None:  # the erase plan plans from the board it sees
            while not stop.is_set():
                scene_pub.put(
                    SceneObjects(
                        stamp_ns=time.time_ns(),
                        count=1,
                        names=["board"],
                        sizes=np.array([[0.16, 0.11, 0.005]]),
                        poses=np.array([[0.55, 0.0, 0.025, 1.0, 0.0, 0.0, 0.0]]),
                    )
                )
                stop.wait(0.1)

        scene_thread = threading.Thread(target=board, daemon=True)
        scene_thread.start()
        thread = stream_states(pub, stop, pose)
        try:
            ok = wait_until(lambda: len(chunks) >= 3 or service.poll() is not None, timeout=30)
            assert ok and len(chunks) >= 3, service.stderr.read() if service.poll() is not None else "no chunks"
        finally:
            stop.set()
            thread.join(2)
            scene_thread.join(2)
            sub.undeclare()
            pub.close()
            scene_pub.close()
    for c in chunks:
        np.testing.assert_array_equal(c.stiffness, np.tile(ablations.POSITION_K, (c.T, 1)))
        assert not c.displacement.any()
        assert c.policy == "scripted:erase"
    assert service.poll() is None, service.stderr.read()
