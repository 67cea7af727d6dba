"""Where `compvla view` reads from: a recorded MCAP episode, a LeRobot dataset, or zenoh live.

Each source feeds a `ComplianceLog` and returns a summary (messages logged by type). Bad input
is a `ViewError` naming the problem (a missing file, not an MCAP, not a converted dataset).
"""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import rerun as rr

from shared import dataset as ds
from shared import se3
from shared.codec import CodecError, decode
from shared.keys import Keys
from shared.messages import CHUNK_HORIZON, CameraFrame, RobotState

from .log import LIVE_TOPICS, ComplianceLog


class ViewError(ValueError):
    pass


# --- a recorded episode --------------------------------------------------------------------------


def from_mcap(path: str | Path, log: ComplianceLog) -> dict[str, int]:
    """Every message of one recorded episode (compvla-recorder's MCAP: one channel per key,
    payloads as they travelled), in the order recorded. Undecodable payloads are skipped and counted."""
    try:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader
    except ImportError as exc:  # pragma: no cover - mcap comes with the recorder extra
        raise ViewError("reading MCAP needs the mcap package (pip install 'compvla[recorder]')") from exc
    path = Path(path)
    if not path.is_file():
        raise ViewError(f"no MCAP file at {path}")
    skipped = 0
    try:
        with path.open("rb") as f:
            for _schema, _channel, message in make_reader(f).iter_messages(log_time_order=True):
                try:
                    msg = decode(message.data)
                except CodecError:
                    skipped += 1
                    continue
                log.message(msg)
    except (McapError, ValueError, EOFError, OSError) as exc:
        if isinstance(exc, ViewError):
            raise
        raise ViewError(f"{path}: not a readable MCAP episode: {type(exc).__name__}: {exc}") from None
    return {**log.counts, **({"skipped": skipped} if skipped else {})}


# --- a LeRobot dataset ---------------------------------------------------------------------------


def _episode_frames(root: Path, episode: int):
    """(timestamps (N,), states (N, 13), actions (N, 26), frame indices (N,)) of one episode."""
    try:
        frames = ds.read_frames(root, extra=("timestamp",))
    except ValueError as exc:
        raise ViewError(str(exc)) from None
    if episode not in frames:
        raise ViewError(f"{root}: no episode {episode} (episodes: {', '.join(map(str, sorted(frames)))})")
    f = frames[episode]
    return f["timestamp"].astype(float), f[ds.STATE_KEY], f[ds.ACTION_KEY], f["frame_index"]


def _videos(root: Path, episode: int) -> dict[str, tuple[Path, float]]:
    """camera -> (its video file, the episode's first timestamp in it), from lerobot's meta/episodes."""
    import pyarrow.parquet as pq

    info_path = root / "meta" / "info.json"
    try:
        info = json.loads(info_path.read_text())
    except (OSError, ValueError) as exc:
        raise ViewError(f"{root}: cannot read meta/info.json: {exc}") from None
    cams = [k for k, f in info.get("features", {}).items() if ds.camera_of(k) is not None and f.get("dtype") == "video"]
    if not cams:
        return {}
    rows = []
    for f in sorted((root / "meta" / "episodes").rglob("*.parquet")):
        rows += [r for r in pq.read_table(f).to_pylist() if r.get("episode_index") == episode]
    if not rows:
        return {}
    row, out = rows[0], {}
    template = info.get("video_path", "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
    for key in cams:
        chunk, file = row.get(f"videos/{key}/chunk_index"), row.get(f"videos/{key}/file_index")
        if chunk is None or file is None:
            continue
        video = root / template.format(video_key=key, chunk_index=chunk, file_index=file)
        if video.is_file():
            out[ds.camera_of(key)] = (video, float(row.get(f"videos/{key}/from_timestamp", 0.0)))
    return out


def from_dataset(root: str | Path, episode: int, log: ComplianceLog) -> dict[str, int]:
    """One episode of a converted dataset with its labels: the TCP path from the states, k and d
    of every frame (`shared.dataset.labels_per_frame`) as the ellipsoid, the plots and the virtual
    target X_t D(d_t), the label's force along the contact axis (k_p,0 |d_p|, the heuristic's
    |f|), the next `CHUNK_HORIZON` frames' poses as the reference, and the cameras' videos frame by frame."""
    root = Path(root)
    if not root.is_dir():
        raise ViewError(f"no dataset directory at {root}")
    t, states, actions, frames = _episode_frames(root, episode)
    T, gripper = ds.pose_from_state(states)
    labels = ds.labels_per_frame(float(gripper[0]), actions)
    k, d = labels["stiffness"], labels["displacement"]
    videos = _videos(root, episode)
    rec = log.rec
    for cam, (video, _) in videos.items():
        rec.log(f"cameras/{cam}", rr.AssetVideo(path=video), static=True)
    for i in range(len(t)):
        stamp = int(round(t[i] * 1e9))
        pose = np.concatenate([T[i][:3, 3], se3.rot_to_quat(T[i][:3, :3])])
        # The dataset keeps no wrench: the force the label stands for, along the contact axis, instead.
        label_force = float(k[i][3] * np.linalg.norm(d[i][3:6]))
        state = RobotState(
            stamp_ns=stamp,
            q=np.zeros(7),  # not shown
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp_pose=pose,
            tcp_twist=np.zeros(6),
            wrench_tcp=np.concatenate([np.zeros(3), _along_contact(d[i][3:6], label_force)]),
            gripper_width=float(gripper[i]),
            mode="dataset",
        )
        log.state(state)
        log.compliance(stamp, k[i], d[i], T[i])
        ahead = T[i : i + CHUNK_HORIZON + 1, :3, 3]
        rec.log("world/chunk/reference", rr.LineStrips3D([ahead], colors=[(40, 200, 120)]))
        for cam, (_video, t0) in videos.items():
            rec.log(f"cameras/{cam}", rr.VideoFrameReference(seconds=t0 + float(frames[i]) / ds.FPS))
    meta = [m for m in ds.read_episodes_meta(root) if m.get("episode_index") == episode]
    if meta:
        rec.log("task", rr.TextLog(json.dumps(meta[0], default=str)), static=True)
    return {"frames": len(t), "cameras": len(videos)}


def _along_contact(d_p: np.ndarray, magnitude: float) -> np.ndarray:
    n = float(np.linalg.norm(d_p))
    return d_p / n * magnitude if n > 1e-9 else np.zeros(3)


# --- live ----------------------------------------------------------------------------------------


class Live:
    """Subscribes the robot's streams and logs them as they come (cameras through a worker thread)."""

    def __init__(self, session, keys: Keys, log: ComplianceLog) -> None:
        from shared.pubsub import WorkerSubscriber, subscribe

        self.log = log
        self._subs = [subscribe(session, getattr(keys, k), t, self._on) for k, t in LIVE_TOPICS]
        self._cameras = WorkerSubscriber(session, keys.cameras, CameraFrame, self._on, capacity=6, name="view-cameras")

    def _on(self, msg, _sample) -> None:
        self.log.message(msg)

    def run(self, stop: threading.Event, duration_s: float | None = None) -> dict[str, int]:
        stop.wait(duration_s)
        return dict(self.log.counts)

    def close(self) -> None:
        from shared.pubsub import undeclare

        undeclare(self._subs, self._cameras)
