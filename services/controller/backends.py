"""Robot backends of the edge controller: where q, dq (and a wrench) come from and where torque goes.

A backend owns the robot's clock and I/O; `loop.ControlLoop` drives it once per 1 ms tick:
`read()` the joint state, run `EdgeController.step`, `write()` the torque and gripper width.
Torques are without gravity: the FR3 (and the sim, as the FR3 does) compensates gravity itself.

- `SimInprocBackend` (`--backend sim-inproc`): the MuJoCo sim's Python API in this process, for
  fast and deterministic evaluation. It is the one place a service imports another service's
  code (docs/architecture.md "Dependency rules"), and it imports it lazily, so the controller
  package imports without mujoco.
- `SimZenohBackend` (`--backend sim`, simzenoh.py): the sim service over zenoh, lockstep through
  the `…/sim/step` query or realtime on `…/sim/command` + `…/sim/state`.
- `FrankaBackend` (`--backend fr3`, shared/fr3_loop.py, with the law in fr3.py): pylibfranka torque
  control. Its bindings hold the GIL, so it only runs inside the dedicated loop process
  (`fr3.Fr3LoopProcess`), the one the teleoperation leader runs in too.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from shared import se3
from shared.tickloop import JointReading  # the one loop's reading, re-exported for the backends

BACKENDS = ("sim-inproc", "sim", "fr3")


class Backend(Protocol):
    """What the control loop needs from a robot."""

    name: str
    lockstep_capable: bool  # True when time advances only per `write` (a sim), so lockstep can run
    self_paced: bool  # True when `read` blocks until the robot's next state (the FR3): the robot is the clock

    def read(self) -> JointReading:
        """The current joint state (cheap: called every tick)."""

    def write(self, tau: np.ndarray, gripper: float) -> None:
        """Command joint torque (Nm, no gravity) and gripper width (m) for the next tick."""

    def now_ns(self) -> int:
        """The backend's clock: robot/sim time as integer ns (the stamps chunks are aligned to)."""

    def wrench(self) -> np.ndarray | None:
        """Compensated TCP wrench (torque, force) in the TCP frame, or None without a sensor."""

    def tau_measured(self) -> np.ndarray | None:
        """Link-side joint torque as the robot reports it, or None."""

    def gripper_width(self) -> float:
        """Measured gripper width, m."""

    def error(self) -> str | None:
        """An error the robot reports (reflex, safety stop), latched; None when all is well."""

    def close(self) -> None: ...


class SimInprocBackend:
    """The MuJoCo sim (services.sim.env.SimEnv) stepped in this process: one `write` = one 1 ms step.

    Time is the sim's (`SimEnv.stamp_ns`: the reset's wall time plus elapsed sim time), so in
    lockstep the loop runs as fast as it computes and stays deterministic; in realtime the loop
    paces the same steps to wall time.
    """

    name = "sim-inproc"
    lockstep_capable = True
    self_paced = False

    def __init__(self, task: str = "erase", seed: int = 0, env=None, **env_options):
        if env is None:
            from services.sim.env import SimEnv  # lazily: the controller imports without mujoco

            env = SimEnv(task, seed, **env_options)
        self.env = env

    def read(self) -> JointReading:
        q, dq = self.env.joint_state()
        return JointReading(self.env.stamp_ns, q, dq)

    def write(self, tau: np.ndarray, gripper: float) -> None:
        self.env.step(tau, gripper)

    def now_ns(self) -> int:
        return self.env.stamp_ns

    def wrench(self) -> np.ndarray | None:
        return self.env.robot.wrench_tcp()

    def tau_measured(self) -> np.ndarray | None:
        return self.env.robot.measured_torque()

    def ft_reading(self) -> dict:
        """The raw wrist F/T reading with its calibration (`shared.messages.FTReading` fields)."""
        wrench, mass, com, T_s_tcp = self.env.robot.ft_raw()
        return {"wrench": wrench, "load_mass": mass, "load_com": com, "tcp_in_sensor": se3.matrix_to_pose(T_s_tcp)}

    def gripper_width(self) -> float:
        return self.env.robot.measured_gripper_width()

    def error(self) -> str | None:
        return self.env.robot.reflex

    def close(self) -> None:
        self.env.close()


def make_backend(name: str, **kwargs) -> Backend:
    """The backend called `name` (see BACKENDS).

    sim: kwargs session, keys, clock (simzenoh.SimZenohBackend). fr3: kwargs robot_ip
    (shared.fr3_loop.FrankaBackend; call it only inside the loop process, see fr3.Fr3LoopProcess).
    """
    if name == "sim-inproc":
        return SimInprocBackend(**kwargs)
    if name == "sim":
        from .simzenoh import SimZenohBackend

        return SimZenohBackend(**kwargs)
    if name == "fr3":
        from shared.fr3_loop import FrankaBackend

        return FrankaBackend(**kwargs)
    raise ValueError(f"unknown backend {name!r}; valid backends: {', '.join(BACKENDS)}")
