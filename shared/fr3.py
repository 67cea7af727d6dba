"""FR3 constants, no model loaded: joint names and limits, rotor inertia, a default posture.

Values are those of franky-sim's `fr3.urdf` (a test checks them against the URDF pinocchio loads).
Note the MuJoCo model (fr3.xml) and Franka's FR3 datasheet use tighter joint ranges on joints
1, 2, 4, 6 and 7 (`Q_MIN_DATASHEET`, `Q_MAX_DATASHEET`); `safety.SafetyLimits` takes those, so a
joint faults before the robot's own limit.
"""

from __future__ import annotations

import math

JOINT_NAMES = tuple(f"fr3_joint{i}" for i in range(1, 8))
Q_MIN = (-2.9007, -1.8361, -2.9007, -3.077, -2.8763, 0.4398, -3.0508)  # rad
Q_MAX = (2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508)  # rad
# Franka's FR3 datasheet ranges (and the MuJoCo model's): the safety layer faults before these.
Q_MIN_DATASHEET = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)  # rad
Q_MAX_DATASHEET = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)  # rad
DQ_MAX = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)  # rad/s
TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # Nm
# Reflected rotor inertia per joint (kg m^2), as franky-sim's fr3.xml models it. The URDF has
# none, which leaves joint 7 with about 1e-3 kg m^2 and a badly scaled M^-1.
ARMATURE = (0.195, 0.195, 0.195, 0.195, 0.074, 0.074, 0.074)
# A well-conditioned configuration: TCP pointing down, about 0.31 m in front of and 0.49 m above the base.
HOME_Q = (0.0, -math.pi / 4, 0.0, -3.0 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)

# The Franka hand and what the tasks hold in it: the sim builds them, plans and operators aim with them.
GRIPPER_MAX_M = 0.08  # the hand's widest opening
ERASER_FACE_BELOW_TCP_M = 0.01  # erase: the eraser's wiping face below the TCP
FINGER_FACE_M = 0.012  # the closed fingers' pushing face, from the TCP along its x (pivot)
