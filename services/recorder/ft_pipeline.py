"""The F/T preprocessing of Appendix B, on a synchronised recording:
tool gravity and inertia compensation, sensor frame -> TCP frame (adjoint), Butterworth
low-pass, magnitude clipping. Offline, so the filter runs forward and backward (no lag).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, filtfilt

from shared import limits
from shared.wrench import contact_wrench_from_reading, transform_wrench


@dataclass(frozen=True)
class ToolLoad:
    """What hangs below the sensor: mass (kg) and centre of mass in the sensor frame (m)."""

    mass: float
    com: tuple[float, float, float]


@dataclass(frozen=True)
class FTConfig:
    cutoff_hz: float = 5.0
    order: int = 2
    max_force: float = limits.LABEL_FORCE_MAX  # N, clip larger magnitudes
    max_torque: float = limits.LABEL_TORQUE_MAX  # Nm


def compensate(readings: np.ndarray, R_ws: np.ndarray, load: ToolLoad, accel_w: np.ndarray | None = None) -> np.ndarray:
    """Remove the tool's weight (and inertia, with its COM accelerations) from (N, 6) readings."""
    out = np.empty_like(readings, dtype=float)
    for i in range(len(readings)):
        out[i] = contact_wrench_from_reading(
            readings[i], R_ws[i], load.mass, np.asarray(load.com), None if accel_w is None else accel_w[i]
        )
    return out


def to_tcp(wrench_s: np.ndarray, T_sensor_tcp: np.ndarray) -> np.ndarray:
    """(N, 6) sensor-frame wrenches about the TCP, in the TCP frame (a fixed calibration T_S^TCP)."""
    return np.stack([transform_wrench(w, T_sensor_tcp) for w in wrench_s])


def lowpass(signal: np.ndarray, fs: float, cfg: FTConfig = FTConfig()) -> np.ndarray:
    """Zero-phase Butterworth low-pass along axis 0; short signals are returned unfiltered."""
    if not 0 < cfg.cutoff_hz < fs / 2:
        raise ValueError(f"cutoff {cfg.cutoff_hz} Hz must lie in (0, {fs / 2}) Hz for a {fs} Hz signal")
    b, a = butter(cfg.order, cfg.cutoff_hz, btype="low", fs=fs)
    pad = 3 * max(len(a), len(b))
    return filtfilt(b, a, signal, axis=0) if len(signal) > pad else np.array(signal, dtype=float)


def clip_magnitude(wrench: np.ndarray, cfg: FTConfig = FTConfig()) -> np.ndarray:
    """Scale torque and force down to their limits, keeping their directions."""
    out = np.array(wrench, dtype=float)
    for block, limit in ((slice(0, 3), cfg.max_torque), (slice(3, 6), cfg.max_force)):
        mag = np.linalg.norm(out[..., block], axis=-1, keepdims=True)
        out[..., block] *= np.minimum(1.0, limit / np.maximum(mag, 1e-12))
    return out


def process(
    readings: np.ndarray,
    R_ws: np.ndarray,
    load: ToolLoad,
    T_sensor_tcp: np.ndarray,
    fs: float,
    cfg: FTConfig = FTConfig(),
    accel_w: np.ndarray | None = None,
) -> np.ndarray:
    """The whole chain, in the paper's order."""
    return clip_magnitude(lowpass(to_tcp(compensate(readings, R_ws, load, accel_w), T_sensor_tcp), fs, cfg), cfg)
