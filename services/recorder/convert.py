"""`compvla-recorder convert MCAP_DIR DATASET_DIR`: MCAP episodes -> a LeRobot dataset (App. B).

Per episode, in the paper's order:
1. Read the streams as recorded: RobotState (joints, gripper; ~100 Hz), the raw wrist F/T
   readings with their calibration (`…/ft/raw`), camera frames (~30 fps), from the scene's
   reset for the episode (its first TaskStatus) on.
2. F/T pipeline at the sensor's own rate (services.recorder.ft_pipeline): gravity and inertial
   compensation of the load below the sensor (its orientation and centre-of-mass acceleration
   from forward kinematics), adjoint transform from the sensor to the TCP frame, zero-phase
   Butterworth low-pass, magnitude clipping. Without raw readings (a robot without a wrist
   sensor) the already compensated `RobotState.wrench_tcp` is filtered and clipped instead.
3. Synchronise to 10 Hz over the span where every stream has data: time-aware linear
   interpolation of joint angles, gripper and wrench; the nearest frame for images.
4. TCP poses from forward kinematics of the joint angles (pinocchio, shared.kinematics); the
   action's twists between consecutive poses (shared.dataset).
5. Compliance labels from the filtered wrench (services.recorder.labels, the paper's heuristic).
6. Write the frames with lerobot's own dataset writer (videos encoded, statistics computed),
   and the episode's seed/outcome into `shared.dataset.EPISODES_META`.

Episodes whose outcome is not "succeeded" are skipped unless asked (`include_failed`).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from shared import dataset as ds
from shared import se3
from shared.codec import CodecError, decode
from shared.kinematics import FR3Kinematics
from shared.messages import CameraFrame, FTReading, RobotState, TaskStatus, TeleopTarget

from .ft_pipeline import FTConfig, ToolLoad, clip_magnitude, compensate, lowpass, to_tcp
from .labels import compliance_labels

log = logging.getLogger("compvla.recorder.convert")


class ConvertError(ValueError):
    """An input that cannot become a dataset (missing directory, no episodes, bad episode)."""


@dataclass
class Episode:
    """The streams of one MCAP episode, decoded, in time order."""

    path: Path
    metadata: dict[str, str]
    state_t: np.ndarray  # (N,) s
    q: np.ndarray  # (N, 7)
    gripper: np.ndarray  # (N,)
    wrench_tcp: np.ndarray  # (N, 6) as the robot reported it
    ft_t: np.ndarray | None = None  # (M,) s
    ft: list[FTReading] = field(default_factory=list)
    frames: dict[str, tuple[np.ndarray, list[np.ndarray]]] = field(default_factory=dict)  # name -> (t, images)
    gripper_cmd_t: np.ndarray | None = None  # (L,) s: the operator's gripper commands (teleop targets)
    gripper_cmd: np.ndarray | None = None  # (L,) m

    @property
    def duration_s(self) -> float:
        return float(self.state_t[-1] - self.state_t[0]) if len(self.state_t) > 1 else 0.0


def read_episode(path: Path, prefix_hint: str | None = None) -> Episode:
    """Decode an MCAP episode written by the recorder; undecodable messages are skipped and counted."""
    from mcap.reader import make_reader

    states: list[RobotState] = []
    ft: list[FTReading] = []
    statuses: list[TaskStatus] = []
    targets: list[tuple[int, TeleopTarget]] = []  # (log time, target)
    state_log: list[tuple[int, int]] = []  # (log time, stamp) of each state
    frames: dict[str, list[CameraFrame]] = {}
    bad = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata: dict[str, str] = {}
        for m in reader.iter_metadata():
            if m.name in ("episode_start", "episode"):
                metadata.update(m.metadata)
        for _, channel, message in reader.iter_messages(log_time_order=True):
            topic = channel.topic
            try:
                if topic.endswith("/robot/state"):
                    states.append(decode(message.data, RobotState))
                    state_log.append((message.log_time, states[-1].stamp_ns))
                elif topic.endswith("/ft/raw"):
                    ft.append(decode(message.data, FTReading))
                elif topic.endswith("/teleop/target"):
                    targets.append((message.log_time, decode(message.data, TeleopTarget)))
                elif topic.endswith("/task/status"):
                    statuses.append(decode(message.data, TaskStatus))
                elif "/camera/" in topic:
                    frame = decode(message.data, CameraFrame)
                    if frame.encoding == "rgb8":
                        frames.setdefault(frame.name, []).append(frame)
            except CodecError:
                bad += 1
    if bad:
        log.warning("skipped undecodable messages", extra={"path": str(path), "count": bad})
    # The episode begins when the scene was reset for it (its first status), not at the command.
    task_id = metadata.get("task_id")
    begin = min((st.stamp_ns for st in statuses if task_id and st.task_id == task_id), default=None)
    if begin is not None:
        states = [s for s in states if s.stamp_ns >= begin]
        ft = [r for r in ft if r.stamp_ns >= begin]
        frames = {name: [fr for fr in fs if fr.stamp_ns >= begin] for name, fs in frames.items()}

    if len(states) < 2:
        raise ConvertError(f"{path.name}: {len(states)} robot states recorded, need at least 2")
    states.sort(key=lambda s: s.stamp_ns)
    t0 = states[0].stamp_ns
    ep = Episode(
        path=path,
        metadata=metadata,
        state_t=np.array([(s.stamp_ns - t0) * 1e-9 for s in states]),
        q=np.stack([s.q for s in states]),
        gripper=np.array([s.gripper_width for s in states]),
        wrench_tcp=np.stack([s.wrench_tcp for s in states]),
    )
    if ft:
        ft.sort(key=lambda r: r.stamp_ns)
        ep.ft, ep.ft_t = ft, np.array([(r.stamp_ns - t0) * 1e-9 for r in ft])
    if targets and len(state_log) > 1:
        # A teleop source stamps on its own clock: place its targets on the robot's clock through
        # the recorder's arrival times, which both streams share.
        log_t, stamp = (np.array(v, dtype=float) for v in zip(*sorted(state_log), strict=True))
        targets.sort(key=lambda lt: lt[0])
        at = np.interp([lt for lt, _ in targets], log_t, stamp)
        keep = at >= states[0].stamp_ns
        ep.gripper_cmd_t = (at[keep] - t0) * 1e-9
        ep.gripper_cmd = np.array([g.gripper for _, g in targets])[keep]
    for name, fs in frames.items():
        fs.sort(key=lambda fr: fr.stamp_ns)
        ep.frames[name] = (np.array([(fr.stamp_ns - t0) * 1e-9 for fr in fs]), [fr.data for fr in fs])
    return ep


def _unique_increasing(t: np.ndarray) -> np.ndarray:
    """Indices of strictly increasing timestamps (np.interp needs them)."""
    keep = np.concatenate([[True], np.diff(t) > 0])
    return np.flatnonzero(keep)


def interp(t_new: np.ndarray, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Time-aware linear interpolation of (N, ...) values sampled at times t."""
    idx = _unique_increasing(t)
    t, values = t[idx], values[idx]
    flat = values.reshape(len(t), -1)
    out = np.stack([np.interp(t_new, t, flat[:, j]) for j in range(flat.shape[1])], axis=1)
    return out.reshape(len(t_new), *values.shape[1:])


def nearest(t_new: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the sample nearest in time to each of t_new."""
    i = np.clip(np.searchsorted(t, t_new), 1, len(t) - 1)
    return np.where(np.abs(t[i - 1] - t_new) <= np.abs(t[i] - t_new), i - 1, i)


def contact_wrench(ep: Episode, kin: FR3Kinematics, cfg: FTConfig) -> tuple[np.ndarray, np.ndarray, str]:
    """(t, (M, 6) TCP-frame contact wrench, source) through the paper's F/T pipeline."""
    if not ep.ft:
        fs = _rate(ep.state_t)
        w = clip_magnitude(lowpass(ep.wrench_tcp, fs, _cfg_for(cfg, fs)), cfg)
        return ep.state_t, w, "robot_state"
    t = ep.ft_t
    q = interp(t, ep.state_t, ep.q)
    T_base_tcp = np.stack([kin.forward(qi) for qi in q])
    readings = np.stack([r.wrench for r in ep.ft])
    # The calibration is fixed for an episode (the first reading's): mass, COM, sensor -> TCP.
    cal = ep.ft[0]
    T_s_tcp = se3.pose_to_matrix(cal.tcp_in_sensor)
    T_tcp_s = se3.inverse(T_s_tcp)
    T_ws = T_base_tcp @ T_tcp_s
    R_ws = T_ws[:, :3, :3]
    com_w = T_ws[:, :3, :3] @ np.asarray(cal.load_com) + T_ws[:, :3, 3]
    fs = _rate(t)
    # The COM's acceleration by differentiating its (low-passed) path: the inertial term.
    com_smooth = lowpass(com_w, fs, _cfg_for(cfg, fs))
    accel = np.gradient(np.gradient(com_smooth, t, axis=0), t, axis=0) if len(t) > 2 else None
    load = ToolLoad(float(cal.load_mass), tuple(float(c) for c in cal.load_com))
    w_s = compensate(readings, R_ws, load, accel)
    w_tcp = to_tcp(w_s, T_s_tcp)
    w = clip_magnitude(lowpass(w_tcp, fs, _cfg_for(cfg, fs)), cfg)
    return t, w, "ft_raw"


def _rate(t: np.ndarray) -> float:
    dt = np.diff(t)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else float(ds.FPS)


def _cfg_for(cfg: FTConfig, fs: float) -> FTConfig:
    """The configured cutoff, lowered below Nyquist when a stream is slower than expected."""
    if cfg.cutoff_hz < fs / 2:
        return cfg
    return FTConfig(cutoff_hz=0.4 * fs, order=cfg.order, max_force=cfg.max_force, max_torque=cfg.max_torque)


@dataclass
class SyncedEpisode:
    t: np.ndarray  # (K,) s from the first state
    state: np.ndarray  # (K, 13)
    action: np.ndarray  # (K, 26)
    wrench: np.ndarray  # (K, 6) filtered TCP-frame contact wrench
    images: dict[str, list[np.ndarray]]
    wrench_source: str


def synchronise(ep: Episode, kin: FR3Kinematics, cameras: list[str], cfg: FTConfig | None = None) -> SyncedEpisode:
    """The episode at 10 Hz with labels, over the span where every stream has data."""
    cfg = cfg or FTConfig()
    for name in cameras:
        if name not in ep.frames or not len(ep.frames[name][0]):
            raise ConvertError(f"{ep.path.name}: no frames of camera {name!r} (has {sorted(ep.frames)})")
    wt, wrench, source = contact_wrench(ep, kin, cfg)
    start = max([ep.state_t[0], wt[0], *(ep.frames[c][0][0] for c in cameras)])
    end = min([ep.state_t[-1], wt[-1], *(ep.frames[c][0][-1] for c in cameras)])
    if end - start < ds.DT:
        raise ConvertError(f"{ep.path.name}: streams overlap for {max(0.0, end - start):.2f} s only")
    t = start + np.arange(int(np.floor((end - start) / ds.DT)) + 1) * ds.DT
    q = interp(t, ep.state_t, ep.q)
    gripper = interp(t, ep.state_t, ep.gripper[:, None])[:, 0]
    # The action's gripper is what the operator commanded (a step, held), not the measured width:
    # fingers closed on an object measure its width while the command squeezes it.
    if ep.gripper_cmd is not None and len(ep.gripper_cmd):
        i = np.clip(np.searchsorted(ep.gripper_cmd_t, t, side="right") - 1, 0, len(ep.gripper_cmd) - 1)
        command = ep.gripper_cmd[i]
    else:
        command = gripper
    w = interp(t, wt, wrench)
    T = np.stack([kin.forward(qi) for qi in q])
    k, d = compliance_labels(w)
    images = {c: [ep.frames[c][1][i] for i in nearest(t, ep.frames[c][0])] for c in cameras}
    return SyncedEpisode(
        t=t,
        state=ds.state_vector(T, gripper).astype(np.float32),
        action=ds.actions_from_trajectory(T, command, q, k, d),
        wrench=w,
        images=images,
        wrench_source=source,
    )


def features(cameras: list[str], image_shapes: dict[str, tuple[int, ...]], use_videos: bool) -> dict:
    feats = {
        ds.STATE_KEY: {"dtype": "float32", "shape": (ds.STATE_DIM,), "names": ds.STATE_NAMES},
        ds.ACTION_KEY: {"dtype": "float32", "shape": (ds.ACTION_DIM,), "names": ds.ACTION_NAMES},
    }
    for c in cameras:
        feats[ds.image_key(c)] = {
            "dtype": "video" if use_videos else "image",
            "shape": tuple(image_shapes[c]),
            "names": ["height", "width", "channels"],
        }
    return feats


@dataclass
class ConvertReport:
    episodes: int = 0
    frames: int = 0
    skipped: list[str] = field(default_factory=list)
    demo_s: float = 0.0  # seconds of demonstration converted
    wall_s: float = 0.0

    @property
    def speedup(self) -> float:
        return self.demo_s / self.wall_s if self.wall_s > 0 else 0.0


def convert(
    mcap_dir: Path,
    dataset_dir: Path,
    repo_id: str | None = None,
    cameras: list[str] | None = None,
    include_failed: bool = False,
    use_videos: bool = True,
    progress: bool = True,
) -> ConvertReport:
    """Convert every finished episode (`*.mcap`) of mcap_dir into a new dataset at dataset_dir."""
    mcap_dir, dataset_dir = Path(mcap_dir), Path(dataset_dir)
    if not mcap_dir.is_dir():
        raise ConvertError(f"{mcap_dir} is not a directory")
    paths = sorted(mcap_dir.glob("*.mcap"))
    partial = sorted(mcap_dir.glob("*.mcap.partial"))
    if partial:
        log.warning(f"ignoring {len(partial)} partial episode(s): run `compvla-recorder repair {mcap_dir}` first")
    if not paths:
        raise ConvertError(f"no episodes (*.mcap) in {mcap_dir}")
    if dataset_dir.exists() and any(dataset_dir.iterdir()):
        raise ConvertError(f"{dataset_dir} exists and is not empty: choose a new dataset directory")
    if dataset_dir.exists():
        dataset_dir.rmdir()  # lerobot creates the root itself
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    kin = FR3Kinematics()
    report = ConvertReport()
    started = time.perf_counter()
    dataset = None
    bar = tqdm(paths, desc="converting", unit="episode", disable=not progress, file=sys.stderr)
    try:
        for path in bar:
            try:
                ep = read_episode(path)
            except (ConvertError, OSError, ValueError) as exc:
                report.skipped.append(f"{path.name}: {exc}")
                continue
            outcome = ep.metadata.get("outcome", "unknown")
            if outcome != "succeeded" and not include_failed:
                report.skipped.append(f"{path.name}: outcome {outcome}")
                continue
            if cameras is None:
                cameras = [c for c in ds.CAMERAS if c in ep.frames] + sorted(set(ep.frames) - set(ds.CAMERAS))
            try:
                synced = synchronise(ep, kin, cameras)
            except ConvertError as exc:
                report.skipped.append(str(exc))
                continue
            if dataset is None:
                shapes = {c: synced.images[c][0].shape for c in cameras}
                dataset = LeRobotDataset.create(
                    repo_id or f"local/{dataset_dir.name}",
                    ds.FPS,
                    features(cameras, shapes, use_videos),
                    root=dataset_dir,
                    robot_type="fr3",
                    use_videos=use_videos,
                )
            instruction = ep.metadata.get("instruction") or ep.metadata.get("task") or "demonstration"
            for i in range(len(synced.t)):
                frame = {ds.STATE_KEY: synced.state[i], ds.ACTION_KEY: synced.action[i], "task": instruction}
                for c in cameras:
                    frame[ds.image_key(c)] = synced.images[c][i]
                dataset.add_frame(frame)
            dataset.save_episode()
            seed = ep.metadata.get("seed")
            ds.append_episode_meta(
                dataset_dir,
                {
                    "episode_index": report.episodes,
                    "seed": int(seed) if seed not in (None, "") else None,
                    "task": ep.metadata.get("task", ""),
                    "instruction": instruction,
                    "outcome": outcome,
                    "metric": float(ep.metadata["metric"]) if ep.metadata.get("metric") else None,
                    "source": path.name,
                    "frames": len(synced.t),
                    "wrench_source": synced.wrench_source,
                },
            )
            report.episodes += 1
            report.frames += len(synced.t)
            report.demo_s += float(synced.t[-1] - synced.t[0]) + ds.DT
            bar.set_postfix(episodes=report.episodes, frames=report.frames)
    finally:
        if dataset is not None:
            dataset.finalize()
    report.wall_s = time.perf_counter() - started
    if report.episodes == 0:
        raise ConvertError(f"no episode of {mcap_dir} could be converted: " + "; ".join(report.skipped))
    return report
