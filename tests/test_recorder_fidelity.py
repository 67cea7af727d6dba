"""The dataset contract against the paper.

1. A chunk built from a window of dataset actions carries the pose, k and d of the same
   instant: the MotionChunk contract applies stiffness[i] at poses[i] = (i + 1) dt, so action
   i of the window must hold the labels of the frame its pose ends at.
2. The largest label the converter can emit (the clipped wrench through the App. B heuristic)
   executes unclamped through the controller's real safety layer: one definition of the limits.
"""

import numpy as np

from services.controller.safety import SafetyLayer
from services.controller.scheduler import Reference
from services.recorder.ft_pipeline import FTConfig, clip_magnitude
from services.recorder.labels import compliance_labels
from shared import chunks, limits, se3
from shared import dataset as ds
from shared.fr3 import HOME_Q


def _trajectory(n=40):
    """Poses moving along x and z with a turn about z; labels that differ at every frame."""
    T = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        T[i, :3, :3] = np.diag([1.0, -1.0, -1.0]) @ se3.exp_so3(np.array([0.0, 0.0, 0.01 * i]))
        T[i, :3, 3] = [0.4 + 0.003 * i, 0.0, 0.3 - 0.001 * i]
    frames = np.arange(n, dtype=float)
    k = np.tile([30.0, 30.0, 30.0, 500.0, 500.0, 500.0], (n, 1))
    k[:, 3] = 200.0 + frames  # frame t has k_x = 200 + t: the frame index is readable from k
    d = np.zeros((n, 6))
    d[:, 5] = 1e-3 * frames
    gripper = 0.08 - 1e-3 * frames
    q = np.tile(np.asarray(HOME_Q), (n, 1)) + 1e-3 * frames[:, None]
    return T, gripper, q, k, d


def test_a_chunk_from_dataset_actions_pairs_each_pose_with_its_own_k_and_d():
    T, gripper, q, k, d = _trajectory()
    actions = ds.actions_from_trajectory(T, gripper, q, k, d)
    horizon = 10
    for t in (0, 5, 20):
        a = ds.unpack_action(actions[t : t + horizon])
        chunk = chunks.from_twists(
            T[t],
            a["twist"].astype(float),
            ds.DT,
            gripper=a["gripper"],
            stiffness=a["stiffness"],
            displacement=a["displacement"],
            seq=0,
            stamp_ns=0,
            obs_stamp_ns=0,
        )
        for i in range(horizon):
            frame = t + i + 1  # poses[i] is the reference (i + 1) dt after the observation
            assert np.allclose(se3.pose_to_matrix(chunk.poses[i]), T[frame], atol=1e-5)
            assert chunk.stiffness[i][3] == k[frame, 3], f"window {t} step {i}: k of another instant"
            assert np.isclose(chunk.displacement[i][5], d[frame, 5])
            assert np.isclose(chunk.gripper[i], gripper[frame])


def test_labels_per_frame_inverts_the_packing():
    T, gripper, q, k, d = _trajectory(12)
    lab = ds.labels_per_frame(float(gripper[0]), ds.actions_from_trajectory(T, gripper, q, k, d))
    assert np.allclose(lab["stiffness"][1:], k[1:]) and np.allclose(lab["displacement"][1:], d[1:])
    assert np.allclose(lab["gripper"], gripper)
    assert np.allclose(lab["stiffness"][0], k[1])  # frame 0's labels are in no action: frame 1's


def test_the_largest_label_the_converter_emits_executes_unclamped():
    # A wrench far above the clip, along an oblique contact axis: the converter's largest label.
    wrench = np.array([[3.0, -40.0, 10.0, 60.0, -200.0, 150.0]])
    clipped = clip_magnitude(wrench, FTConfig())
    k, d = compliance_labels(clipped)
    k, d = k[0], d[0]
    assert np.isclose(np.linalg.norm(d[3:]), limits.D_POS_MAX) and np.isclose(np.linalg.norm(d[:3]), limits.D_ROT_MAX)
    assert np.isclose(k[3] * np.linalg.norm(d[3:]), limits.LABEL_FORCE_MAX)  # the spring gives the clipped 30 N
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.diag([1.0, -1.0, -1.0]), [0.307, 0.0, 0.487]
    layer = SafetyLayer()
    out = layer.reference(Reference(pose, np.zeros(6), k, d, 0.04, seq=1), np.asarray(HOME_Q), np.zeros(7), pose, 0)
    assert out is not None and not layer.faults
    assert sum(layer.clamps.values()) == 0, f"the safety layer changed a label: {dict(layer.clamps)}"
    assert np.allclose(out.stiffness, k) and np.allclose(out.displacement, d)
    # The force the controller will apply along d is the demonstrated 30 N, not less.
    assert np.isclose(out.stiffness[3] * np.linalg.norm(out.displacement[3:]), limits.LABEL_FORCE_MAX)
