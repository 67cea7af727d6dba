"""What `compvla view` shows, logged into a rerun recording from the project's messages.

One `ComplianceLog` per recording; every source (zenoh live, a recorded MCAP episode, a LeRobot
dataset, the evaluation harness) feeds it the same messages, so the picture is the same:

    world/tcp                    Transform3D: the TCP pose in the base frame
    world/tcp/stiffness          Ellipsoids3D at the TCP in its translational compliance frame
                                 (axes of R~ = compliance_frame(d_p), half-sizes k_p * STIFFNESS_M_PER_N_PER_M)
    world/tcp/wrench             Arrows3D: the measured contact force in the TCP frame (FORCE_M_PER_N)
    world/tcp_path               LineStrips3D: where the TCP has been (the last PATH_POINTS states)
    world/chunk/reference        LineStrips3D + Points3D: the current chunk's reference poses
    world/virtual_target         Points3D: X_v = X_d D(d), the reference displaced by d now
    world/teleop_target          Points3D: a teleoperation source's target (demonstrations)
    world/scene/<object>         Boxes3D: the task objects as the scene reports them
    cameras/<name>               Image / EncodedImage (or a VideoFrameReference into a dataset's video)
    plots/stiffness              Scalars k = (k_rx, k_ry, k_rz, k_x, k_y, k_z) in force now (N/m, Nm/rad)
    plots/displacement           Scalars d = (d_rx, d_ry, d_rz, d_x, d_y, d_z) (m, rad)
    plots/force                  Scalars f = (f_x, f_y, f_z, |f|) at the TCP (N)
    plots/energy_tank            Scalars: the controller's energy tank level and bound (J), when its tank is on
    task                         TextLog: task starts, stops and outcomes

Time is the timeline `time`: seconds since the first message of the recording (messages are
stamped on the robot's clock, sim time in simulation).
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np
import rerun as rr

from shared import se3
from shared.compliance import compliance_frame
from shared.messages import (
    CameraFrame,
    ControllerStatus,
    Message,
    MotionChunk,
    RobotState,
    SceneObjects,
    TaskCommand,
    TaskStatus,
    TeleopTarget,
)

# What a live view subscribes, by its key in `Keys` (the cameras come through a worker thread).
LIVE_TOPICS: tuple[tuple[str, type[Message]], ...] = (
    ("robot_state", RobotState),
    ("policy_chunk", MotionChunk),
    ("controller_status", ControllerStatus),
    ("scene_objects", SceneObjects),
    ("task_status", TaskStatus),
    ("task_command", TaskCommand),
    ("teleop_target", TeleopTarget),
)
TIMELINE = "time"
STIFFNESS_M_PER_N_PER_M = 5e-5  # ellipsoid half-size per N/m: 3000 N/m -> 15 cm, 200 N/m -> 1 cm
FORCE_M_PER_N = 0.01  # wrench arrow length per N
PATH_POINTS = 2000
K_NAMES = ["k_rx", "k_ry", "k_rz", "k_x", "k_y", "k_z"]
D_NAMES = ["d_rx", "d_ry", "d_rz", "d_x", "d_y", "d_z"]
F_NAMES = ["f_x", "f_y", "f_z", "|f|"]


def xyzw(pose_wxyz: np.ndarray) -> list[float]:
    """The messages' quaternion (w, x, y, z) as rerun's (x, y, z, w)."""
    w, x, y, z = (float(v) for v in pose_wxyz)
    return [x, y, z, w]


def chunk_step(chunk: MotionChunk, t_ns: int) -> int:
    """The step of `chunk` in force at `t_ns`: step i applies at obs_stamp + (i + 1) dt (clipped)."""
    i = int(np.ceil((t_ns - chunk.obs_stamp_ns) / (chunk.dt * 1e9))) - 1
    return min(max(i, 0), chunk.T - 1)


def virtual_target(T_d: np.ndarray, d: np.ndarray) -> np.ndarray:
    """X_v = X_d D with D = (Exp(d_R), d_p), the paper's virtual target (App. A.2), as a 4x4."""
    D = np.eye(4)
    D[:3, :3] = se3.exp_so3(np.asarray(d[:3], dtype=float))
    D[:3, 3] = d[3:6]
    return T_d @ D


def energy_tank(st: ControllerStatus) -> tuple[float | None, float]:
    """(level, bound) of the controller's energy tank in J, or (None, 0) when its tank is off."""
    bound = float(getattr(st, "energy_tank_max_j", 0.0) or 0.0)
    return (float(st.energy_tank_j), bound) if bound > 0.0 else (None, 0.0)


class ComplianceLog:
    """Logs the project's messages into one rerun recording (thread-safe: live sources call it from
    zenoh callbacks and a camera worker at once)."""

    def __init__(self, rec: rr.RecordingStream) -> None:
        self.rec = rec
        self._lock = threading.Lock()
        self._t0_ns: int | None = None
        self._last_ns = 0
        self._path: deque = deque(maxlen=PATH_POINTS)
        self.chunk: MotionChunk | None = None
        self.counts: dict[str, int] = {}  # messages logged, by type (a summary for the command line)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("plots/stiffness", rr.SeriesLines(names=K_NAMES), static=True)
        rec.log("plots/displacement", rr.SeriesLines(names=D_NAMES), static=True)
        rec.log("plots/force", rr.SeriesLines(names=F_NAMES), static=True)
        rec.log("plots/energy_tank", rr.SeriesLines(names=["level", "bound"]), static=True)

    # -- time -------------------------------------------------------------------------------------
    def at(self, stamp_ns: int) -> None:
        """Log at `stamp_ns` of the robot's clock."""
        if self._t0_ns is None:
            self._t0_ns = stamp_ns
        self._last_ns = stamp_ns
        self.rec.set_time(TIMELINE, duration=(stamp_ns - self._t0_ns) * 1e-9)

    def at_latest(self, stamp_ns: int) -> None:
        """Log a message stamped on another clock (the gateway's task commands, the policy's
        statuses: wall time) at the robot time last seen, so that the timeline does not jump."""
        self.at(self._last_ns if self._t0_ns is not None else stamp_ns)

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    # -- messages ---------------------------------------------------------------------------------
    def message(self, msg: Message) -> None:
        """Any message of the project (others are ignored)."""
        handler = {
            RobotState: self.state,
            MotionChunk: self.chunk_msg,
            ControllerStatus: self.controller,
            CameraFrame: self.camera,
            SceneObjects: self.scene,
            TaskStatus: self.task_status,
            TaskCommand: self.task_command,
            TeleopTarget: self.teleop,
        }.get(type(msg))
        if handler is not None:
            handler(msg)

    def state(self, st: RobotState, from_chunk: bool = True) -> None:
        """The state; with `from_chunk`, also k and d of the last chunk's step in force then (a source
        that knows what the controller tracked logs that with `compliance` instead)."""
        with self._lock:
            self.at(st.stamp_ns)
            self._count("RobotState")
            rec = self.rec
            rec.log("world/tcp", rr.Transform3D(translation=st.tcp_pose[:3], quaternion=xyzw(st.tcp_pose[3:7])))
            f = st.wrench_tcp[3:]
            rec.log("world/tcp/wrench", rr.Arrows3D(origins=[[0.0, 0.0, 0.0]], vectors=[f * FORCE_M_PER_N]))
            rec.log("plots/force", rr.Scalars([*f.tolist(), float(np.linalg.norm(f))]))
            self._path.append(st.tcp_pose[:3].copy())
            if len(self._path) % 10 == 1:  # the path at 10 Hz of states is plenty to look at
                rec.log("world/tcp_path", rr.LineStrips3D([np.asarray(self._path)]))
            chunk = self.chunk
            if from_chunk and chunk is not None and chunk.obs_stamp_ns <= st.stamp_ns:
                i = chunk_step(chunk, st.stamp_ns)
                self._compliance(chunk.stiffness[i], chunk.displacement[i], se3.pose_to_matrix(chunk.poses[i]))

    def compliance(self, stamp_ns: int, k: np.ndarray, d: np.ndarray, T_ref: np.ndarray | None) -> None:
        """k, d (and the reference they displace) in force at `stamp_ns`: for sources without chunks."""
        with self._lock:
            self.at(stamp_ns)
            self._compliance(np.asarray(k, dtype=float), np.asarray(d, dtype=float), T_ref)

    def _compliance(self, k: np.ndarray, d: np.ndarray, T_ref: np.ndarray | None) -> None:
        rec = self.rec
        rec.log("plots/stiffness", rr.Scalars(k))
        rec.log("plots/displacement", rr.Scalars(d))
        R = compliance_frame(d[3:6])
        rec.log(
            "world/tcp/stiffness",
            rr.Ellipsoids3D(
                half_sizes=[np.maximum(k[3:6], 1.0) * STIFFNESS_M_PER_N_PER_M],
                quaternions=[rr.Quaternion(xyzw=xyzw(se3.rot_to_quat(R)))],
                colors=[(80, 140, 255, 90)],
                fill_mode=rr.components.FillMode.TransparentFillMajorWireframe,
            ),
        )
        if T_ref is not None:
            X_v = virtual_target(T_ref, d)
            rec.log("world/virtual_target", rr.Points3D([X_v[:3, 3]], radii=0.008, colors=[(255, 80, 40)]))

    def chunk_msg(self, chunk: MotionChunk) -> None:
        with self._lock:
            self.at(chunk.obs_stamp_ns)  # the state it answers: on the robot's clock
            self._count("MotionChunk")
            self.chunk = chunk
            pts = np.vstack([chunk.start_pose[:3], chunk.poses[:, :3]])
            self.rec.log("world/chunk/reference", rr.LineStrips3D([pts], colors=[(40, 200, 120)]))
            self.rec.log("world/chunk/reference/knots", rr.Points3D(chunk.poses[:, :3], radii=0.003))

    def controller(self, st: ControllerStatus) -> None:
        tank, bound = energy_tank(st)
        if tank is None:
            return
        with self._lock:
            self.at(st.stamp_ns)
            self._count("ControllerStatus")
            self.rec.log("plots/energy_tank", rr.Scalars([tank, bound]))

    def camera(self, frame: CameraFrame) -> None:
        with self._lock:
            self.at(frame.stamp_ns)
            self._count("CameraFrame")
            path = f"cameras/{frame.name}"
            if frame.encoding == "jpeg":
                self.rec.log(path, rr.EncodedImage(contents=frame.data.tobytes(), media_type="image/jpeg"))
            else:
                self.rec.log(path, rr.Image(frame.data))

    def scene(self, objs: SceneObjects) -> None:
        with self._lock:
            self.at(objs.stamp_ns)
            self._count("SceneObjects")
            for name, pose, size in zip(objs.names, objs.poses, objs.sizes, strict=True):
                self.rec.log(
                    f"world/scene/{rr.escape_entity_path_part(name)}",
                    rr.Boxes3D(
                        centers=[pose[:3]],
                        half_sizes=[size],
                        quaternions=[rr.Quaternion(xyzw=xyzw(pose[3:7]))],
                        colors=[(160, 160, 170, 120)],
                    ),
                )

    def teleop(self, target: TeleopTarget) -> None:
        with self._lock:
            self.at_latest(target.stamp_ns)
            self._count("TeleopTarget")
            self.rec.log("world/teleop_target", rr.Points3D([target.pose[:3]], radii=0.006, colors=[(230, 180, 30)]))

    def task_status(self, st: TaskStatus) -> None:
        with self._lock:
            key = (st.task_id, st.state, st.source)
            if key == getattr(self, "_last_status", None):
                return  # statuses repeat at 1 Hz: log the changes
            self._last_status = key
            self.at_latest(st.stamp_ns)
            self._count("TaskStatus")
            text = f"{st.source or 'task'}: {st.task} {st.state}" + (f" ({st.reason})" if st.reason else "")
            self.rec.log("task", rr.TextLog(text, level="INFO" if st.state != "failed" else "WARN"))

    def task_command(self, cmd: TaskCommand) -> None:
        with self._lock:
            self.at_latest(cmd.stamp_ns)
            self._count("TaskCommand")
            self.chunk = None if cmd.command == "start" else self.chunk
            self.rec.log("task", rr.TextLog(f"command {cmd.command} {cmd.task} {cmd.task_id}".strip()))
