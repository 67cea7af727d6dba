"""The messages services exchange (docs/architecture.md, "Messages").

Each message is a pydantic model with a schema version. Arrays are numpy arrays with a
declared dtype and shape; a shape may name a field (``"T"``) whose value fixes that
dimension. Construction from Python casts lists and safely-castable arrays to the declared
dtype; the codec (`shared.codec`) is strict and requires the declared dtype on the wire.

Units SI, timestamps integer nanoseconds, 6-vectors rotation first, poses (x, y, z, qw, qx,
qy, qz), frames as in the architecture page.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator

# The motion chunk of the paper: T = 25 steps of 0.1 s (2.5 s ahead), a new one every step. The
# defaults of MotionChunk, the policies' horizon and the dataset's frame rate (one frame a step).
CHUNK_HORIZON = 25
CHUNK_DT_S = 0.1

# Upper bounds that keep a malformed-but-parseable message from exhausting memory downstream.
MAX_STR = 4096
MAX_HORIZON = 1000
# A unit quaternion on the wire may have float32 round-off but no more.
QUAT_NORM_TOL = 1e-3


@dataclass(frozen=True)
class ArraySpec:
    """Declared dtype and shape of an array field; a str dimension names an int field."""

    dtype: np.dtype
    shape: tuple[int | str, ...] | None  # None: any shape (checked by the model itself)

    def resolve(self, values: dict[str, Any]) -> tuple[int, ...] | None:
        if self.shape is None:
            return None
        return tuple(values[d] if isinstance(d, str) else d for d in self.shape)


def _to_array(dtype: np.dtype):
    def convert(value: Any) -> np.ndarray:
        if isinstance(value, np.ndarray):
            if value.dtype == dtype:
                return value  # what the codec hands over: no call into numpy
            if not np.can_cast(value.dtype, dtype, "safe"):
                raise ValueError(f"dtype {value.dtype} cannot be cast safely to {dtype}")
            return value.astype(dtype, copy=False)
        if isinstance(value, (bytes, bytearray, memoryview)) and dtype == np.uint8:
            return np.frombuffer(value, dtype=np.uint8)
        arr = np.asarray(value)
        if arr.dtype == object:
            raise ValueError("not a numeric array")
        return arr.astype(dtype, copy=False) if arr.dtype != dtype else arr

    return convert


def Array(dtype: str | type, *shape: int | str, any_shape: bool = False) -> Any:
    """Annotated numpy field with its `ArraySpec` attached for the model and the codec."""
    dt = np.dtype(dtype)
    spec = ArraySpec(dt, None if any_shape else tuple(shape))
    return Annotated[np.ndarray, BeforeValidator(_to_array(dt)), spec]


class Message(BaseModel):
    """Base of every wire message: strict fields, finite floats, a schema version."""

    model_config = ConfigDict(
        arbitrary_types_allowed=True, extra="forbid", allow_inf_nan=False, validate_assignment=False
    )
    SCHEMA_VERSION: ClassVar[int] = 1
    array_specs: ClassVar[dict[str, ArraySpec]] = {}

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        cls.array_specs = {
            name: meta
            for name, info in cls.model_fields.items()
            for meta in info.metadata
            if isinstance(meta, ArraySpec)
        }

    @model_validator(mode="after")
    def _check_arrays(self) -> Message:
        values = self.__dict__
        for name, spec in self.array_specs.items():
            arr = values[name]
            expected = spec.resolve(values)
            if expected is not None and arr.shape != expected:
                raise ValueError(f"{name}: shape {arr.shape}, expected {expected}")
            # A finite sum proves every element finite; only otherwise look closer (huge values).
            if arr.dtype.kind == "f" and not math.isfinite(arr.sum()) and not np.isfinite(arr).all():
                raise ValueError(f"{name}: contains NaN or infinity")
        return self


# |norm - 1| <= tol as bounds on the squared norm: fewer numpy calls, each of which costs ~20 us
# in a process that has just woken up (every 10 Hz consumer), where the arithmetic costs nothing.
_QUAT_N2_MIN, _QUAT_N2_MAX = (1.0 - QUAT_NORM_TOL) ** 2, (1.0 + QUAT_NORM_TOL) ** 2


def _check_quaternions(name: str, poses: np.ndarray) -> None:
    if poses.ndim == 1:
        w, x, y, z = poses[3:7].tolist()
        lo = hi = w * w + x * x + y * y + z * z
    elif len(poses) == 0:
        return
    else:
        q = poses[:, 3:7]
        n2 = (q * q).sum(axis=-1)
        lo, hi = float(n2.min()), float(n2.max())
    if not (_QUAT_N2_MIN <= lo and hi <= _QUAT_N2_MAX):
        bad = lo if abs(math.sqrt(lo) - 1.0) > abs(math.sqrt(hi) - 1.0) else hi
        raise ValueError(f"{name}: quaternion (w, x, y, z) must have unit norm, got norm {math.sqrt(bad):.4g}")


class MotionChunk(Message):
    """A predicted motion chunk (paper Eq. 2-3), the contract between policy and controller.

    Timing: knot 0 of the reference trajectory is `start_pose` at `obs_stamp_ns`; `twists[i]`
    is the body twist held over step i, and `poses[i]` = poses[i-1] Exp(twists[i] dt) is the
    pose at obs_stamp_ns + (i + 1) dt. `gripper[i]`, `stiffness[i]` and `displacement[i]`
    apply at that same time. k is diagonal in the compliance frames, d is in the TCP frame.
    """

    # The largest a valid chunk can be on the wire: T = MAX_HORIZON (26 doubles a step, 208 KB)
    # and its strings at their limits, with room for msgpack's framing. Receivers refuse larger
    # payloads by length, before parsing them.
    MAX_WIRE_BYTES: ClassVar[int] = 512 * 1024

    seq: int = Field(ge=0)
    stamp_ns: int = Field(ge=0)
    obs_stamp_ns: int = Field(ge=0)
    task_id: str = Field(default="", max_length=MAX_STR)
    policy: str = Field(default="", max_length=MAX_STR)
    dt: float = Field(default=CHUNK_DT_S, gt=0.0, le=10.0)
    T: int = Field(default=CHUNK_HORIZON, ge=1, le=MAX_HORIZON)
    start_pose: Array("<f8", 7)
    twists: Array("<f8", "T", 6)
    poses: Array("<f8", "T", 7)
    gripper: Array("<f8", "T")
    stiffness: Array("<f8", "T", 6)
    displacement: Array("<f8", "T", 6)

    @model_validator(mode="after")
    def _check_chunk(self) -> MotionChunk:
        _check_quaternions("start_pose", self.start_pose)
        _check_quaternions("poses", self.poses)
        if self.stiffness.min() < 0.0:
            raise ValueError("stiffness: must be non-negative (N/m, Nm/rad)")
        return self


class RobotState(Message):
    """Robot state at `stamp_ns`: joints, TCP pose/twist (base frame pose, body twist) and wrench."""

    stamp_ns: int = Field(ge=0)
    q: Array("<f8", 7)
    dq: Array("<f8", 7)
    tau_measured: Array("<f8", 7)
    tcp_pose: Array("<f8", 7)
    tcp_twist: Array("<f8", 6)
    wrench_tcp: Array("<f8", 6)
    gripper_width: float = 0.0
    mode: str = Field(default="", max_length=MAX_STR)
    energy_tank_j: float = Field(default=0.0, ge=0.0)  # the controller's energy tank level, J (0: none)

    @model_validator(mode="after")
    def _check_pose(self) -> RobotState:
        _check_quaternions("tcp_pose", self.tcp_pose)
        return self


class CameraFrame(Message):
    """One camera image. rgb8: data is (height, width, 3) uint8; jpeg: data is the encoded bytes."""

    stamp_ns: int = Field(ge=0)
    name: str = Field(min_length=1, max_length=256)
    width: int = Field(ge=1, le=16384)
    height: int = Field(ge=1, le=16384)
    encoding: Literal["rgb8", "jpeg"] = "rgb8"
    data: Array("|u1", any_shape=True)

    @model_validator(mode="after")
    def _check_image(self) -> CameraFrame:
        if self.encoding == "rgb8":
            if self.data.shape != (self.height, self.width, 3):
                raise ValueError(f"data: rgb8 shape {self.data.shape}, expected {(self.height, self.width, 3)}")
        elif self.data.ndim != 1 or self.data.size == 0:
            raise ValueError("data: jpeg data must be a non-empty 1-D byte array")
        return self


class ControllerStatus(Message):
    """Controller health and timing, published at 10 Hz."""

    stamp_ns: int = Field(ge=0)
    mode: Literal["idle", "hold", "tracking", "fault", "stopped"]
    backend: str = Field(default="", max_length=256)
    chunk_seq: int = -1
    chunk_age_ms: float = 0.0
    tick_p50_us: float = 0.0
    tick_p99_us: float = 0.0
    period_p50_us: float = 0.0
    period_p99_us: float = 0.0
    jitter_us: float = 0.0
    deadline_misses: int = Field(default=0, ge=0)
    ticks: int = Field(default=0, ge=0)
    clamps: dict[str, int] = Field(default_factory=dict)
    faults: list[str] = Field(default_factory=list)
    reason: str = Field(default="", max_length=MAX_STR)
    energy_tank_j: float = Field(default=0.0, ge=0.0)  # energy tank level, J
    energy_tank_max_j: float = Field(default=0.0, ge=0.0)  # its bound, J (0: tank off)


# A `start` with a task_id is acknowledged by the scene's owner (the controller's in-process sim
# or the sim service: its TaskStatus `running` for that task_id) and by the policy (its own
# TaskStatus for it) within this long, or the task fails; a `stop` naming a task_id concerns that
# task only.
TASK_ACK_TIMEOUT_S = 3.0


class TaskCommand(Message):
    """Start an episode with an instruction, stop it, or reset the scene."""

    stamp_ns: int = Field(ge=0)
    command: Literal["start", "stop", "reset"]
    task_id: str = Field(default="", max_length=256)
    task: str = Field(default="", max_length=256)
    instruction: str = Field(default="", max_length=MAX_STR)
    seed: int | None = None


class TaskStatus(Message):
    """Lifecycle and outcome of a task episode, published on change and at 1 Hz."""

    stamp_ns: int = Field(ge=0)
    task_id: str = Field(default="", max_length=256)
    task: str = Field(default="", max_length=256)
    instruction: str = Field(default="", max_length=MAX_STR)
    state: Literal["idle", "running", "succeeded", "failed", "stopped"]
    metric: float = 0.0
    reason: str = Field(default="", max_length=MAX_STR)
    elapsed_s: float = Field(default=0.0, ge=0.0)
    source: str = Field(default="", max_length=256)


class JointTorqueCommand(Message):
    """Joint torques without gravity (Nm, FR3 joints 1..7) and a gripper width (m), for the sim
    (`…/sim/command`, and the request of the lockstep exchange `…/sim/step`).
    `steps` physics steps of 1 ms are taken per command in lockstep (ignored in realtime)."""

    stamp_ns: int = Field(ge=0)
    seq: int = Field(default=0, ge=0)
    tau: Array("<f8", 7)
    gripper: float | None = Field(default=None, ge=0.0, le=0.2)
    steps: int = Field(default=1, ge=1, le=1000)


class ServiceHealth(Message):
    """Answer of a service's health queryable (`…/health/<service>`)."""

    stamp_ns: int = Field(ge=0)
    service: str = Field(min_length=1, max_length=256)
    state: Literal["starting", "ok", "degraded", "error", "stopping"]
    detail: dict[str, str | int | float | bool] = Field(default_factory=dict)
    pid: int = 0
    host: str = Field(default="", max_length=256)
    uptime_s: float = 0.0


class TeleopTarget(Message):
    """A teleoperation source's target for the follower's TCP (`…/teleop/target`, up to 1 kHz):
    a leader arm's TCP pose or a scripted operator's. The controller follows it with slight
    compliance only when started with `--teleop`, and holds when targets stop coming."""

    stamp_ns: int = Field(ge=0)
    seq: int = Field(default=0, ge=0)
    source: str = Field(default="", max_length=256)  # "leader:<host>" | "scripted:<task>"
    pose: Array("<f8", 7)  # TCP target in the base frame
    gripper: float = Field(default=0.08, ge=0.0, le=0.08)  # width, m

    @model_validator(mode="after")
    def _check_pose(self) -> TeleopTarget:
        _check_quaternions("pose", self.pose)
        return self


class FTReading(Message):
    """A wrist F/T sensor's raw reading with its calibration (`…/ft/raw`, at the state rate).

    `wrench` is what the sensor measures in its own frame, rotation first (torque, force), the
    load below it included; `load_mass` (kg) and `load_com` (m, sensor frame) describe that
    load, `tcp_in_sensor` is the TCP pose in the sensor frame. The recorder's converter runs the
    paper's F/T pipeline (App. B) on these readings."""

    stamp_ns: int = Field(ge=0)
    wrench: Array("<f8", 6)
    load_mass: float = Field(ge=0.0, le=100.0)
    load_com: Array("<f8", 3)
    tcp_in_sensor: Array("<f8", 7)

    @model_validator(mode="after")
    def _check_pose(self) -> FTReading:
        _check_quaternions("tcp_in_sensor", self.tcp_in_sensor)
        return self


class SceneObjects(Message):
    """The task objects as a perception system sees them (`…/scene/objects`, 10 Hz): what an
    operator sees of the scene, not the sim's hidden state (no masses, springs or frictions).
    Object i is `names[i]`, its pose in the base frame `poses[i]` and its box half-extents
    `sizes[i]` (m; a cylinder: radius, radius, half-height)."""

    stamp_ns: int = Field(ge=0)
    count: int = Field(ge=0, le=64)
    names: list[Annotated[str, Field(max_length=256)]] = Field(default_factory=list, max_length=64)
    poses: Array("<f8", "count", 7)
    sizes: Array("<f8", "count", 3)

    @model_validator(mode="after")
    def _check(self) -> SceneObjects:
        if len(self.names) != self.count:
            raise ValueError(f"names: {len(self.names)} names for {self.count} objects")
        _check_quaternions("poses", self.poses)
        return self

    def pose(self, name: str) -> np.ndarray:
        """The 4x4 pose of object `name` (KeyError naming the known objects)."""
        if name not in self.names:
            raise KeyError(f"no object {name!r} in the scene (objects: {', '.join(self.names)})")
        from shared.se3 import pose_to_matrix

        return pose_to_matrix(self.poses[self.names.index(name)])


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        MotionChunk,
        RobotState,
        CameraFrame,
        ControllerStatus,
        TaskCommand,
        TaskStatus,
        JointTorqueCommand,
        ServiceHealth,
        TeleopTarget,
        FTReading,
        SceneObjects,
    )
}
