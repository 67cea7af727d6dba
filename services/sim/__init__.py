"""MuJoCo FR3 service. Off-screen rendering needs a GL backend without a display: EGL by default."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
