"""The LeRobot dataset layout: the contract between the recorder's converter and the policy.

A converted demonstration is a LeRobot dataset at `FPS` (10 Hz, the chunk step of the paper):

- ``observation.images.<camera>``: video features of the cameras in `CAMERAS` (rgb, H x W x 3).
- ``observation.state`` (13): TCP rotation matrix flattened row-major (9), TCP position in the
  base frame (3), gripper width (1).
- ``action`` (26): at step t, everything of the instant t+1 that the step reaches: the TCP body
  twist (omega, v) that takes the pose of step t to that of step t+1 in one step (6), the
  gripper width of step t+1 (1), the compliance labels k (6) and d (6) of step t+1, and the
  joint angles of step t+1 (7, the auxiliary target). One packed feature because lerobot's data
  loader gives future windows (the chunk) to ``action`` only; `ACTION_NAMES` names every channel.

  Why t+1 for k and d too: a window of actions t..t+T-1 becomes a MotionChunk whose ``poses[i]``
  is the reference at (i+1) dt after the observation and whose ``stiffness[i]``,
  ``displacement[i]``, ``gripper[i]`` apply at that same time (shared/messages.py). So action i
  of the window must carry the k and d of the pose X_{t+i+1} it ends at: the paper pairs k, d
  with the reference pose of the same instant (App. A.1's L_c conditioned on X; App. A.2 builds
  X_v from the reference of the same t). The labels of frame 0 are in no action (its pose is
  the observation, never a chunk's target); `labels_per_frame` gives frame 0 those of frame 1.

Per-episode facts lerobot has no field for (scene seed, outcome, metric, source MCAP file) are
in `EPISODES_META`, one JSON object per line, keyed by ``episode_index``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from shared import se3
from shared.messages import CHUNK_DT_S

FPS = round(1.0 / CHUNK_DT_S)  # one frame per chunk step: a window of actions is a chunk
DT = 1.0 / FPS
CAMERAS = ("front", "side", "wrist")
IMAGE_PREFIX = "observation.images."  # lerobot's camera features: IMAGE_PREFIX + camera name
STATE_KEY = "observation.state"
ACTION_KEY = "action"
EPISODES_META = "meta/compvla_episodes.jsonl"

STATE_DIM = 13
CONDITION_DIM = 13  # the compliance expert's per-step pose condition has the state's layout
MOTION_DIM = 7  # twist (6) + gripper (1)
COMPLIANCE_DIM = 12  # k (6) + d (6)
JOINT_DIM = 7
ACTION_DIM = MOTION_DIM + COMPLIANCE_DIM + JOINT_DIM

TWIST = slice(0, 6)
GRIPPER = 6
STIFFNESS = slice(7, 13)
DISPLACEMENT = slice(13, 19)
JOINTS = slice(19, 26)
MOTION = slice(TWIST.start, GRIPPER + 1)  # twist + gripper: what the action expert predicts
COMPLIANCE = slice(STIFFNESS.start, DISPLACEMENT.stop)  # k + d: what the compliance expert predicts

_AXES6 = ("rx", "ry", "rz", "x", "y", "z")
STATE_NAMES = [f"R{i}{j}" for i in range(3) for j in range(3)] + ["x", "y", "z", "gripper"]
ACTION_NAMES = (
    [f"twist_{a}" for a in ("wx", "wy", "wz", "vx", "vy", "vz")]
    + ["gripper"]
    + [f"k_{a}" for a in _AXES6]
    + [f"d_{a}" for a in _AXES6]
    + [f"q{i}" for i in range(1, 8)]
)
assert len(STATE_NAMES) == STATE_DIM and len(ACTION_NAMES) == ACTION_DIM
assert (MOTION.stop, COMPLIANCE.stop, JOINTS.stop) == (MOTION_DIM, MOTION_DIM + COMPLIANCE_DIM, ACTION_DIM)


def image_key(camera: str) -> str:
    return IMAGE_PREFIX + camera


def camera_of(key: str) -> str | None:
    """The camera of an image feature's key (`image_key`'s inverse); None for any other key."""
    return key[len(IMAGE_PREFIX) :] if key.startswith(IMAGE_PREFIX) else None


def state_vector(T: np.ndarray, gripper: float | np.ndarray) -> np.ndarray:
    """(..., 13) state from (..., 4, 4) TCP poses and gripper widths."""
    T = np.asarray(T, dtype=float)
    g = np.broadcast_to(np.asarray(gripper, dtype=float), T.shape[:-2])[..., None]
    return np.concatenate([T[..., :3, :3].reshape(*T.shape[:-2], 9), T[..., :3, 3], g], axis=-1)


def pose_from_state(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 4, 4) poses and (...) gripper widths from states.

    The 9 rotation entries become the nearest rotation (Frobenius norm): a float32, de-normalised
    or learned state is not exactly one. For M = U S V^T that is U V^T when det(U V^T) = +1, else
    U diag(1, 1, -1) V^T: flipping the axis of the smallest singular value costs least, and a
    reflection (det -1) would not be a pose at all."""
    state = np.asarray(state, dtype=float)
    R = state[..., :9].reshape(*state.shape[:-1], 3, 3)
    u, _, vt = np.linalg.svd(R)
    u[..., :, -1] *= np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)[..., None]
    R = u @ vt
    T = np.zeros((*state.shape[:-1], 4, 4))
    T[..., :3, :3], T[..., :3, 3], T[..., 3, 3] = R, state[..., 9:12], 1.0
    return T, state[..., 12]


def pack_action(twist, gripper, k, d, q) -> np.ndarray:
    """(N, 26) actions from (N, 6) twists, (N,) grippers, (N, 6) k, (N, 6) d, (N, 7) joints."""
    return np.concatenate(
        [np.asarray(twist), np.asarray(gripper)[:, None], np.asarray(k), np.asarray(d), np.asarray(q)], axis=1
    ).astype(np.float32)


def unpack_action(action: np.ndarray) -> dict[str, np.ndarray]:
    a = np.asarray(action)
    return {
        "twist": a[..., TWIST],
        "gripper": a[..., GRIPPER],
        "stiffness": a[..., STIFFNESS],
        "displacement": a[..., DISPLACEMENT],
        "joints": a[..., JOINTS],
    }


def actions_from_trajectory(T: np.ndarray, gripper: np.ndarray, q: np.ndarray, k: np.ndarray, d: np.ndarray):
    """(N, 26) actions of an (N,) trajectory at `FPS` with per-frame labels k, d (N, 6): action t
    moves pose t to pose t+1 and carries gripper, k, d and q of frame t+1 (the last action
    repeats the last frame: zero twist)."""
    n = len(T)
    nxt = np.minimum(np.arange(n) + 1, n - 1)
    twist = np.stack([se3.body_twist_between(T[i], T[j], DT) for i, j in enumerate(nxt)])
    return pack_action(twist, np.asarray(gripper)[nxt], np.asarray(k)[nxt], np.asarray(d)[nxt], np.asarray(q)[nxt])


def labels_per_frame(first_gripper: float, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Gripper (N,), k (N, 6) and d (N, 6) of each frame of an episode's (N, 26) actions: frame
    t's are action t-1's (the inverse of `actions_from_trajectory`). Frame 0's gripper is the
    measured one (`first_gripper`, from the state); its k and d are in no action and taken
    from frame 1."""
    a = unpack_action(actions)
    prev = np.maximum(np.arange(len(actions)) - 1, 0)
    gripper = np.asarray(a["gripper"], dtype=float)[prev]
    if len(gripper):
        gripper[0] = first_gripper
    return {"gripper": gripper, "stiffness": a["stiffness"][prev], "displacement": a["displacement"][prev]}


def read_frames(root: str | Path, extra: tuple[str, ...] = ()) -> dict[int, dict[str, np.ndarray]]:
    """episode_index -> {"frame_index", STATE_KEY (N, 13), ACTION_KEY (N, 26), *extra} in frame
    order, from every data/**/*.parquet of a converted dataset. A ValueError says what is not as
    this contract has it (no parquet files, a missing column, a state or action of another width)."""
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - pyarrow comes with lerobot[dataset]
        raise ValueError("reading a dataset needs pyarrow (pip install 'compvla[policy]')") from exc
    root = Path(root)
    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise ValueError(f"{root}: no data/**/*.parquet files: not a converted LeRobot dataset")
    columns = ["episode_index", "frame_index", STATE_KEY, ACTION_KEY, *extra]
    parts: dict[int, list[dict[str, np.ndarray]]] = {}
    for f in files:
        missing = [c for c in columns if c not in pq.read_schema(f).names]
        if missing:
            raise ValueError(f"{root}: {f.relative_to(root)} has no column(s) {missing}")
        table = pq.read_table(f, columns=columns)
        if table.num_rows == 0:
            continue
        cols = {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}
        for c in (STATE_KEY, ACTION_KEY):
            cols[c] = np.stack(cols[c]).astype(float)
        if cols[STATE_KEY].shape[1:] != (STATE_DIM,) or cols[ACTION_KEY].shape[1:] != (ACTION_DIM,):
            raise ValueError(
                f"{root}: {f.relative_to(root)}: {STATE_KEY} {cols[STATE_KEY].shape[1:]} / {ACTION_KEY} "
                f"{cols[ACTION_KEY].shape[1:]}, expected ({STATE_DIM},) / ({ACTION_DIM},)"
            )
        ep = cols.pop("episode_index")
        for e in np.unique(ep):
            m = ep == e
            parts.setdefault(int(e), []).append({c: v[m] for c, v in cols.items()})
    out = {}
    for e, chunks in parts.items():
        merged = {c: np.concatenate([p[c] for p in chunks]) for c in chunks[0]}
        order = np.argsort(merged["frame_index"], kind="stable")
        out[e] = {c: v[order] for c, v in merged.items()}
    return out


def read_episodes_meta(root: str | Path) -> list[dict]:
    path = Path(root) / EPISODES_META
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append_episode_meta(root: str | Path, record: dict) -> None:
    path = Path(root) / EPISODES_META
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
