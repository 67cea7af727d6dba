"""Wrench arithmetic shared by the sim's F/T emulation and the recorder's F/T pipeline.

Wrenches are rotation first, (torque, force), as everywhere in the project.
"""

from __future__ import annotations

import numpy as np

GRAVITY = np.array([0.0, 0.0, -9.81])


def transform_wrench(wrench_a: np.ndarray, T_ab: np.ndarray) -> np.ndarray:
    """The same wrench taken about frame b's origin and expressed in b: W_b = Ad_{T_ab}^T W_a.

    Written out (Ad^T = [[R^T, -R^T hat(p)], [0, R^T]]): torque R^T (tau_a - p x f_a), force
    R^T f_a, in floats: the 6x6 adjoint costs more than the product on the sim's 1 kHz path."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (row[:3] for row in T_ab[:3, :3].tolist())
    px, py, pz = T_ab[:3, 3].tolist()
    tx, ty, tz, fx, fy, fz = np.asarray(wrench_a, dtype=float).tolist()
    mx, my, mz = tx - (py * fz - pz * fy), ty - (pz * fx - px * fz), tz - (px * fy - py * fx)  # tau - p x f
    return np.array(
        [
            r00 * mx + r10 * my + r20 * mz,
            r01 * mx + r11 * my + r21 * mz,
            r02 * mx + r12 * my + r22 * mz,
            r00 * fx + r10 * fy + r20 * fz,
            r01 * fx + r11 * fy + r21 * fz,
            r02 * fx + r12 * fy + r22 * fz,
        ]
    )


def load_wrench(
    R_ws: np.ndarray, mass: float, com_s: np.ndarray, gravity: np.ndarray = GRAVITY, accel_w: np.ndarray | None = None
) -> np.ndarray:
    """The wrench a rigid load below a sensor needs from it (sensor frame, about its origin).

    The load's weight, and with `accel_w` (its centre of mass' acceleration in the world
    frame) its inertia force, `m (a - g)`; its moment about the sensor is com x force.
    Subtracting this from a reading leaves what the environment does to the load.
    """
    lin = -gravity if accel_w is None else np.asarray(accel_w, dtype=float) - gravity
    fx, fy, fz = (R_ws.T @ (mass * lin)).tolist()
    cx, cy, cz = np.asarray(com_s, dtype=float).tolist()
    return np.array([cy * fz - cz * fy, cz * fx - cx * fz, cx * fy - cy * fx, fx, fy, fz])  # (com x force, force)


def contact_wrench_from_reading(
    reading_s: np.ndarray, R_ws: np.ndarray, mass: float, com_s: np.ndarray, accel_w: np.ndarray | None = None
) -> np.ndarray:
    """The wrench the robot exerts on its environment through the load, from a sensor reading.

    `reading_s` is what the sensor's parent side applies to the load (MuJoCo's force/torque
    sensor convention, and an F/T sensor read as "force on the tool"). The load needs
    `load_wrench` of it; what is left over is pushed into the environment.
    """
    return np.asarray(reading_s, dtype=float) - load_wrench(R_ws, mass, com_s, accel_w=accel_w)
