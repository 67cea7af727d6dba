"""Wrench arithmetic shared by the sim's F/T emulation and the recorder's F/T pipeline.

Wrenches are rotation first, (torque, force), as everywhere in the project.
"""

from __future__ import annotations

import numpy as np

from shared import se3

GRAVITY = np.array([0.0, 0.0, -9.81])


def transform_wrench(wrench_a: np.ndarray, T_ab: np.ndarray) -> np.ndarray:
    """The same wrench taken about frame b's origin and expressed in b: W_b = Ad_{T_ab}^T W_a."""
    return se3.adjoint(T_ab).T @ np.asarray(wrench_a, dtype=float)


def load_wrench(
    R_ws: np.ndarray, mass: float, com_s: np.ndarray, gravity: np.ndarray = GRAVITY, accel_w: np.ndarray | None = None
) -> np.ndarray:
    """The wrench a rigid load below a sensor needs from it (sensor frame, about its origin).

    The load's weight, and with `accel_w` (its centre of mass' acceleration in the world
    frame) its inertia force, `m (a - g)`; its moment about the sensor is com x force.
    Subtracting this from a reading leaves what the environment does to the load.
    """
    lin = -gravity if accel_w is None else np.asarray(accel_w, dtype=float) - gravity
    force_s = R_ws.T @ (mass * lin)
    return np.concatenate([se3.cross(np.asarray(com_s, dtype=float), force_s), force_s])


def contact_wrench_from_reading(
    reading_s: np.ndarray, R_ws: np.ndarray, mass: float, com_s: np.ndarray, accel_w: np.ndarray | None = None
) -> np.ndarray:
    """The wrench the robot exerts on its environment through the load, from a sensor reading.

    `reading_s` is what the sensor's parent side applies to the load (MuJoCo's force/torque
    sensor convention, and an F/T sensor read as "force on the tool"). The load needs
    `load_wrench` of it; what is left over is pushed into the environment.
    """
    return np.asarray(reading_s, dtype=float) - load_wrench(R_ws, mass, com_s, accel_w=accel_w)
