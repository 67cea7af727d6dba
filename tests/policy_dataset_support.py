"""A small LeRobot dataset in the `shared.dataset` layout, written with lerobot's own writer.

The overfitting test's dataset (tests/test_policy_train.py), in the layout `compvla-recorder
convert` writes: the same features (``observation.state`` 13, packed ``action`` 26, one video or
image feature per camera), the same 10 Hz, per-frame instructions. (A converted recording, the
session's `erase_demos`, goes through the same training path in that test file.) Each episode is a smooth TCP
path (pointing down, moving in the plane with a slight rotation about z and a gripper ramp)
with compliance labels that change along it (one axis softening as if in contact, d along it)
and images in which a bright square moves with the TCP: everything the policy must predict
follows from the observation, so a model can overfit it.

A unique module name: the installed `tests` package of a dependency shadows ours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared import se3
from shared.dataset import (
    ACTION_KEY,
    ACTION_NAMES,
    FPS,
    STATE_KEY,
    STATE_NAMES,
    actions_from_trajectory,
    image_key,
    state_vector,
)

INSTRUCTIONS = ("erase the whiteboard", "wipe the board clean")
REPO_ID = "local/compvla_test"


def episode_arrays(index: int, length: int) -> dict[str, np.ndarray]:
    """Poses (N, 4, 4), gripper (N,), joints (N, 7), k (N, 6), d (N, 6) of episode `index`.

    The path eases out (its speed falls to zero at the last frame), so that the last action's
    zero twist (`actions_from_trajectory` repeats the last pose) is no outlier."""
    t = np.arange(length) / FPS
    duration = (length - 1) / FPS
    u = t / duration
    s = duration * (2 * u - u**2)  # eased time: ds/dt = 2 (1 - u)
    phase = index * 0.9
    down = np.diag([1.0, -1.0, -1.0])
    T = np.tile(np.eye(4), (length, 1, 1))
    for i, si in enumerate(s):
        T[i, :3, :3] = down @ se3.exp_so3(np.array([0.0, 0.0, 0.25 * np.sin(0.8 * si + phase)]))
        T[i, :3, 3] = [
            0.45 + 0.08 * np.sin(0.6 * si + phase),
            0.08 * np.cos(0.5 * si + phase),
            0.25 + 0.03 * np.sin(0.7 * si + 2 * phase),
        ]
    gripper = 0.04 + 0.03 * np.sin(0.4 * s + phase)
    q = 0.3 * np.sin(s[:, None] * (0.2 + 0.05 * np.arange(7)) + phase)
    contact = np.clip((t - 0.5) / 1.5, 0.0, 1.0)  # softens from k_max towards k_min along z
    k = np.tile([30.0, 30.0, 30.0, 500.0, 500.0, 500.0], (length, 1))
    k[:, 5] = 500.0 - 300.0 * contact
    k[:, 2] = 30.0 - 20.0 * contact
    d = np.zeros((length, 6))
    d[:, 5] = 0.02 * contact
    d[:, 2] = 0.05 * contact
    return {"T": T, "gripper": gripper, "q": q, "k": k, "d": d}


def render(T: np.ndarray, camera: int, size: int) -> np.ndarray:
    """(size, size, 3) uint8: a dark background with a bright square at the TCP's (x, y)."""
    img = np.full((size, size, 3), 30, dtype=np.uint8)
    img[..., camera % 3] = 60
    x, y = T[:3, 3][:2]
    u = int(np.clip((x - 0.33) / 0.24 * (size - 6), 0, size - 6))
    v = int(np.clip((y + 0.1) / 0.2 * (size - 6), 0, size - 6))
    if camera % 2:
        u, v = v, u
    img[v : v + 6, u : u + 6] = (240, 220, 200)
    return img


def write_dataset(
    root: str | Path,
    *,
    episodes: int = 2,
    length: int = 30,
    cameras: tuple[str, ...] = ("front", "side"),
    size: int = 32,
    use_videos: bool = True,
    repo_id: str = REPO_ID,
) -> Path:
    """Write the dataset to `root` (which must not exist) and return it."""
    from lerobot.datasets import LeRobotDataset

    features = {
        STATE_KEY: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }
    for cam in cameras:
        features[image_key(cam)] = {
            "dtype": "video" if use_videos else "image",
            "shape": (size, size, 3),
            "names": ["height", "width", "channels"],
        }
    ds = LeRobotDataset.create(repo_id, FPS, features, root=root, robot_type="fr3", use_videos=use_videos)
    for e in range(episodes):
        a = episode_arrays(e, length)
        states = state_vector(a["T"], a["gripper"]).astype(np.float32)
        actions = actions_from_trajectory(a["T"], a["gripper"], a["q"], a["k"], a["d"])
        for i in range(length):
            frame = {STATE_KEY: states[i], ACTION_KEY: actions[i], "task": INSTRUCTIONS[e % len(INSTRUCTIONS)]}
            for c, cam in enumerate(cameras):
                frame[image_key(cam)] = render(a["T"][i], c, size)
            ds.add_frame(frame)
        ds.save_episode(parallel_encoding=False)
    ds.finalize()
    return Path(root)
