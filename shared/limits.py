"""The compliance limits every side agrees on: labels, safety layer, ablations (one definition).

The recorder's labels (App. B) give the contact axis k_low(|f|) >= K_LOW_MIN and the displacement
|d| = |f| / k_low, with |f| clipped to LABEL_FORCE_MAX / LABEL_TORQUE_MAX. So the largest label
the converter can emit is |d_p| = LABEL_FORCE_MAX / K_LOW_MIN_P and |d_R| = LABEL_TORQUE_MAX /
K_LOW_MIN_R; the safety layer's displacement and spring bounds are derived from those, so every
label executes unclamped, and a policy cannot ask for more than a demonstration could show.
SI units; 6-vectors rotation first, (Nm/rad, N/m).
"""

from __future__ import annotations

# The paper's stiffness heuristic (App. B): (k_max, k_min, f_min, f_max) per space.
LABEL_RULE_P = (500.0, 200.0, 1.0, 15.0)  # N/m, N
LABEL_RULE_R = (30.0, 10.0, 0.1, 2.5)  # Nm/rad, Nm
K_LOW_MIN_P = LABEL_RULE_P[1]
K_LOW_MIN_R = LABEL_RULE_R[1]

# The converter's clip on the filtered contact wrench.
LABEL_FORCE_MAX = 30.0  # N
LABEL_TORQUE_MAX = 5.0  # Nm

# The largest virtual displacement a label can carry (and the safety layer's bound on |d|).
D_POS_MAX = LABEL_FORCE_MAX / K_LOW_MIN_P  # 0.15 m
D_ROT_MAX = LABEL_TORQUE_MAX / K_LOW_MIN_R  # 0.5 rad

# The safety layer's bound on the spring |K d| along d: above the labels' clip, so a label is
# never scaled, with headroom for a learned policy's overshoot.
FORCE_MAX = 40.0  # N
MOMENT_MAX = 10.0  # Nm

# Stiffness bounds. K_MAX is the FR3's Cartesian impedance limit (libfranka accepts up to
# 300 Nm/rad and 3000 N/m) and the stiffest position control this runtime executes.
K_MIN = (1.0, 1.0, 1.0, 10.0, 10.0, 10.0)
K_MAX = (300.0, 300.0, 300.0, 3000.0, 3000.0, 3000.0)
POSITION_K = K_MAX  # the `position` ablation and the pi0 baseline: stiff, no displacement

# The paper's Fixed K (Table 3): the heuristic's k_max in every direction.
FIXED_K = (LABEL_RULE_R[0],) * 3 + (LABEL_RULE_P[0],) * 3

assert LABEL_FORCE_MAX <= FORCE_MAX and LABEL_TORQUE_MAX <= MOMENT_MAX
