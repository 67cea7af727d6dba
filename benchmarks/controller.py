"""Edge controller speed: per-tick compute against a robosuite OSC port, and the 1 kHz loop's timing.

    python benchmarks/controller.py [--quick]

The last line printed is a JSON object. Its parts:

1. `tick_*`: `EdgeController.step` (FR3 kinematics update + scheduler + safety layer + GIC law +
   torque limits: one call, as `loop.ControlLoop` times it) in a tracking scenario. The plant is
   pinocchio's forward dynamics of the same FR3 model (gravity off, as the FR3 compensates it,
   viscous joint damping 0.2 Nm s/rad), closed through the controller at 1 ms steps. A scripted
   policy observes the TCP, and 40 ms later (inference latency) delivers a MotionChunk planned from
   that observation (T = 25, dt = 0.1 s): every 100 ms, so the scheduler blends on every switch.
   The path is a horizontal circle with an orientation wobble; k varies along and between chunks
   (K and C are rebuilt on most ticks) and d is nonzero in rotation and translation (the Exp of
   d_R runs every tick). Warm-up ticks (start-up hold and the first chunks) are not recorded.
2. `osc_*`: a port of robosuite 1.5's OSC_POSE step (`RobosuiteOSCPort` below: update +
   `run_controller`, numpy only; robosuite's numba is not used, i.e. this is its
   `MUJOCO_NUMBA=0`-like path; with numba on, robosuite 1.5.2's own OSC_POSE step measured
   p50 93 us / p99 226-250 us on this project's 2-core VM for its Panda env) on the SAME FR3
   states in the same ticks, tracking the same reference pose. Both sides
   COUNT their kinematics/dynamics update: EdgeController.step runs FR3Kinematics.update (FK,
   Jacobian, M^-1 by pinocchio), the OSC port runs its own pinocchio update (FK, world-aligned
   Jacobian, M by CRBA, bias torque by RNEA) in place of robosuite's mj_forward reads. Per tick the
   order of the two calls alternates. Extra keys also give both without their update
   (`tick_law_*`: a shadow EdgeController fed the same inputs, its kinematics updated outside the
   timer; `osc_law_*`: `run_controller` on the inputs just computed) and the updates alone.
   `tick_oracle_*`: the whole tick in its Python forms (`GICGains(compiled=False)`: scheduler,
   safety layer and the law's numpy oracle in place of the one compiled call), kinematics update
   included, on the same states (its torque checked against the compiled tick's to 1e-9 Nm);
   `tick_law_oracle_*` the same without its update; `gic_law_*` / `gic_law_oracle_*`:
   `GICController.compute_torque` alone, compiled and oracle, on the shadow's state and reference.
   `tick_p50_minus_kin_us`: what the tick costs beyond pinocchio's kinematics.
   `startup_*`: a fresh process up to its first tick with numba's cache cold and warm.
3. `inproc_*`: `ControlLoop` in `realtime` clock against `SimInprocBackend` (erase scene, no
   cameras, no zenoh telemetry) for 3 s (quick) / 10 s (full) after 1 s of warm-up (hold). Chunks
   are pre-planned along the same kind of path, encoded with shared.codec, and delivered by a
   thread that decodes each one (as the service's zenoh callback does) and queues it when sim time
   reaches its arrival. The period statistics are the loop's own (`ControlLoop.stats`, its window
   set to cover the whole run). A deadline miss is loop.py's: a period between tick starts longer
   than 1.5 nominal periods (1.5 ms); the rate is misses per measured period. Ticks the loop skips
   when it falls more than 20 ticks behind count once (one long period); `inproc_ticks_lost` gives
   the deficit of ticks against wall time.
4. `fr3_*`: the same against franky-sim's libfranka-protocol server through the `fr3` backend,
   when that backend exists (see `measure_fr3`); otherwise null, with the reason printed.

Timings are wall-clock (`time.perf_counter_ns`) with the garbage collector left on (the loop
freezes its start-up objects out of it; the compute part here does not). `fixed_work_*` times a
fixed workload of a tick's size in the same loop: `host_p99_over_p50` is the host's own spread,
to read `tick_p99_over_p50` against. On a loaded 2-core machine expect the p99s to move between runs.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.controller.core import EdgeController  # noqa: E402
from services.controller.gic import GICController, GICGains  # noqa: E402
from services.controller.loop import MISS_FACTOR, ControlLoop  # noqa: E402
from shared import chunks, codec, se3  # noqa: E402
from shared.fr3 import HOME_Q, TAU_MAX  # noqa: E402
from shared.kinematics import TCP_FRAME, FR3Kinematics, build_arm_model  # noqa: E402
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON, MAX_HORIZON, MotionChunk  # noqa: E402

MS = 1_000_000
DT = CHUNK_DT_S  # s, chunk step
T_STEPS = CHUNK_HORIZON
CHUNK_EVERY_MS = 100  # the policy's rate (10 Hz)
LATENCY_MS = 40  # observation -> chunk arrival


# -- chunk stream ------------------------------------------------------------------------------


class TrackingPath:
    """Desired TCP motion from T0: a horizontal circle (cosine speed ramp) and an orientation wobble.

    `stiffness(t)` and `displacement(t)` vary smoothly in time, so consecutive knots differ (k and
    d interpolate on every tick) and so do consecutive chunks.
    """

    def __init__(self, T0: np.ndarray, radius=0.04, speed=0.04, ramp=1.0):
        self.T0 = np.array(T0, dtype=float)
        self.radius, self.speed, self.ramp = radius, speed, ramp
        self.centre = self.T0[:3, 3] - np.array([radius, 0.0, 0.0])

    def _arc(self, t: float) -> float:
        t = max(0.0, t)
        if t < self.ramp:
            return self.speed * (t - self.ramp / math.pi * math.sin(math.pi * t / self.ramp)) / 2.0
        return self.speed * (t - self.ramp / 2.0)

    def pose(self, t: float) -> np.ndarray:
        phi = self._arc(t) / self.radius
        s = min(max(t, 0.0) / self.ramp, 1.0)  # wobble amplitude ramps in with the speed
        w = s * np.array([0.06 * math.sin(0.8 * t), 0.05 * math.sin(0.6 * t), 0.12 * math.sin(0.5 * t)])
        T = np.eye(4)
        T[:3, :3] = self.T0[:3, :3] @ se3.exp_so3(w)
        T[:3, 3] = self.centre + self.radius * np.array([math.cos(phi), math.sin(phi), 0.0])
        return T

    @staticmethod
    def stiffness(t: float) -> np.ndarray:
        rot = 30.0 + 15.0 * math.sin(2 * math.pi * t / 1.3)
        return np.array(
            [
                rot,
                rot + 5.0,
                rot - 5.0,
                700.0 + 400.0 * math.sin(2 * math.pi * t / 1.7),
                600.0 + 300.0 * math.sin(2 * math.pi * t / 2.3 + 1.0),
                800.0 + 200.0 * math.sin(2 * math.pi * t / 1.1 + 2.0),
            ]
        )

    @staticmethod
    def displacement(t: float) -> np.ndarray:
        return np.array(
            [
                0.02 * math.sin(0.7 * t),
                0.02 * math.cos(0.7 * t),
                0.0,
                0.006 * math.sin(1.1 * t),
                0.006 * math.cos(0.9 * t),
                0.003,
            ]
        )


def say(line: str) -> None:
    """One figure line, out at once (the benchmark runs for minutes)."""
    print(line, flush=True)


def build_chunk(
    seq: int, obs_ns: int, start: np.ndarray, path: TrackingPath, t_obs: float, horizon: int = T_STEPS
) -> MotionChunk:
    """A chunk from `start` (the pose observed at obs_ns, path time t_obs) onto the path's next knots."""
    times = [t_obs + (i + 1) * DT for i in range(horizon)]
    knots = [start] + [path.pose(t) for t in times]
    return chunks.from_knots(
        knots,
        DT,
        seq=seq,
        stamp_ns=obs_ns + LATENCY_MS * MS,
        obs_stamp_ns=obs_ns,
        gripper=np.full(horizon, 0.04),
        stiffness=np.array([path.stiffness(t) for t in times]),
        displacement=np.array([path.displacement(t) for t in times]),
    )


# -- robosuite OSC_POSE, ported -----------------------------------------------------------------


def orientation_error(desired: np.ndarray, current: np.ndarray) -> np.ndarray:
    """robosuite's `control_utils.orientation_error`: half the sum of the column cross products.

    For desired = Exp(w) current with small w it is about w (base frame); it is sin-like for
    large errors, not a Log. Written with np.cross on 3-vectors, as robosuite does.
    """
    rc1, rc2, rc3 = current[0:3, 0], current[0:3, 1], current[0:3, 2]
    rd1, rd2, rd3 = desired[0:3, 0], desired[0:3, 1], desired[0:3, 2]
    return 0.5 * (np.cross(rc1, rd1) + np.cross(rc2, rd2) + np.cross(rc3, rd3))


def opspace_matrices(mass_matrix, J_full, J_pos, J_ori):
    """robosuite 1.5's `opspace_matrices`: M^-1 by inv, the three Lambdas by pinv, the nullspace matrix."""
    M_inv = np.linalg.inv(mass_matrix)
    lambda_full = np.linalg.pinv(np.dot(np.dot(J_full, M_inv), J_full.T))
    lambda_pos = np.linalg.pinv(np.dot(np.dot(J_pos, M_inv), J_pos.T))
    lambda_ori = np.linalg.pinv(np.dot(np.dot(J_ori, M_inv), J_ori.T))
    J_bar = np.dot(np.dot(M_inv, J_full.T), lambda_full)  # dynamically consistent generalized inverse
    nullspace_matrix = np.eye(J_full.shape[-1]) - np.dot(J_bar, J_full)
    return lambda_full, lambda_pos, lambda_ori, nullspace_matrix


def nullspace_torques(mass_matrix, nullspace_matrix, initial_joint, joint_pos, joint_vel, joint_kp=10.0):
    """robosuite's `nullspace_torques`: a critically damped joint spring to the initial joints, through N^T."""
    joint_kv = np.sqrt(joint_kp) * 2
    pose_torques = np.dot(mass_matrix, joint_kp * (initial_joint - joint_pos) - joint_kv * joint_vel)
    return np.dot(nullspace_matrix.T, pose_torques)


class RobosuiteOSCPort:
    """robosuite 1.5 `OperationalSpaceController` (OSC_POSE) per-step work, on the FR3 through pinocchio.

    Reproduced: the default configuration (kp = 150 on all six axes, damping ratio 1 so
    kd = 2 sqrt(kp), impedance_mode "fixed", input_ref_frame "base" at the identity, no
    interpolator, uncouple_pos_ori True), `Controller.update` (site pose, site linear and angular
    velocity, position/orientation Jacobians, mass matrix, bias torque) and `run_controller`
    (goal in the base frame to world, position error, cross-product orientation error, velocity
    errors against the fixed base, F = kp e + kd (-v), `opspace_matrices`, decoupled wrench
    Lambda_pos F_pos and Lambda_ori F_ori, torque J^T F + torque_compensation +
    `nullspace_torques`), then the robot's clip to the torque limits.
    Not reproduced: MuJoCo itself (mj_forward and mj_fullM are replaced by pinocchio on the same
    FR3 model the GIC uses, so both see identical J, M, q, dq, pose), and `set_goal`, which robosuite
    runs at the policy rate, not per step: here the goal is set outside the timer. The bias torque
    is Coriolis/centrifugal only (gravity zero in the model), since the FR3 compensates gravity.
    """

    def __init__(self, kp=150.0, damping_ratio=1.0, initial_joint=HOME_Q):
        self.model = build_arm_model()
        self.model.gravity.linear[:] = 0.0
        self.data = self.model.createData()
        self.site = self.model.getFrameId(TCP_FRAME)
        self.kp = np.full(6, float(kp))
        self.kd = 2 * np.sqrt(self.kp) * damping_ratio
        self.initial_joint = np.array(initial_joint, dtype=float)
        self.origin_pos, self.origin_ori = np.zeros(3), np.eye(3)  # the base frame
        self.base_vel = np.zeros(3)  # fixed base: its site velocity is zero
        self.torque_min, self.torque_max = -np.array(TAU_MAX), np.array(TAU_MAX)
        self.goal_pos, self.goal_ori = np.zeros(3), np.eye(3)

    def set_goal(self, T_goal: np.ndarray) -> None:
        """Absolute goal pose (base frame). robosuite's absolute input: goal_pos, goal_ori as given."""
        self.goal_pos = np.array(T_goal[:3, 3])
        self.goal_ori = np.array(T_goal[:3, :3])

    def update(self, q: np.ndarray, dq: np.ndarray) -> None:
        """The state robosuite's `Controller.update` reads out of mj_forward, here from pinocchio."""
        model, data = self.model, self.data
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacement(model, data, self.site)
        J = pin.getFrameJacobian(model, data, self.site, pin.LOCAL_WORLD_ALIGNED)  # (v; w), world axes
        M = pin.crba(model, data, q)
        self.mass_matrix = np.triu(M) + np.triu(M, 1).T  # pinocchio fills the upper triangle
        self.torque_compensation = pin.nonLinearEffects(model, data, q, dq).copy()
        oMf = data.oMf[self.site]
        self.ref_pos = np.array(oMf.translation)
        self.ref_ori_mat = np.array(oMf.rotation)
        self.J_pos = np.array(J[:3])
        self.J_ori = np.array(J[3:])
        self.J_full = np.array(np.vstack([self.J_pos, self.J_ori]))
        self.joint_pos, self.joint_vel = q, dq
        self.ref_pos_vel = np.dot(self.J_pos, dq)
        self.ref_ori_vel = np.dot(self.J_ori, dq)

    def run_controller(self) -> np.ndarray:
        desired_world_pos = self.origin_pos + np.dot(self.origin_ori, self.goal_pos)
        desired_world_ori = np.dot(self.origin_ori, self.goal_ori)
        ori_error = orientation_error(desired_world_ori, self.ref_ori_mat)
        position_error = desired_world_pos - self.ref_pos
        vel_pos_error = -(self.ref_pos_vel - self.base_vel)
        desired_force = np.multiply(position_error, self.kp[0:3]) + np.multiply(vel_pos_error, self.kd[0:3])
        vel_ori_error = -(self.ref_ori_vel - self.base_vel)
        desired_torque = np.multiply(ori_error, self.kp[3:6]) + np.multiply(vel_ori_error, self.kd[3:6])
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(
            self.mass_matrix, self.J_full, self.J_pos, self.J_ori
        )
        decoupled_wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        torques = np.dot(self.J_full.T, decoupled_wrench) + self.torque_compensation
        torques += nullspace_torques(
            self.mass_matrix, nullspace_matrix, self.initial_joint, self.joint_pos, self.joint_vel
        )
        return torques

    def step(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """One control step as robosuite runs it per sim step: update, run_controller, clip."""
        self.update(q, dq)
        return np.clip(self.run_controller(), self.torque_min, self.torque_max)


def check_osc_port() -> None:
    """Sanity of the port: the orientation error's sign and scale, dynamic consistency, zero at rest."""
    osc = RobosuiteOSCPort()
    q = np.array(HOME_Q) + 0.1
    osc.update(q, np.zeros(7))
    w = np.array([0.01, -0.02, 0.015])
    err = orientation_error(se3.exp_so3(w) @ osc.ref_ori_mat, osc.ref_ori_mat)
    assert np.allclose(err, w, atol=1e-5), err
    _, _, _, N = opspace_matrices(osc.mass_matrix, osc.J_full, osc.J_pos, osc.J_ori)
    assert np.abs(osc.J_full @ np.linalg.inv(osc.mass_matrix) @ N.T).max() < 1e-8  # no TCP acceleration
    osc.initial_joint = q.copy()
    osc.set_goal(np.vstack([np.hstack([osc.ref_ori_mat, osc.ref_pos[:, None]]), [0, 0, 0, 1]]))
    assert np.abs(osc.step(q, np.zeros(7))).max() < 1e-9


# -- part 1 and 2: per-tick compute --------------------------------------------------------------


class Plant:
    """Rigid-body FR3 (pinocchio ABA, gravity off as the FR3 compensates it), semi-implicit Euler."""

    def __init__(self, q):
        self.model = build_arm_model()
        self.model.gravity.linear[:] = 0.0
        self.data = self.model.createData()
        self.q = np.array(q, dtype=float)
        self.dq = np.zeros(7)

    def step(self, tau, dt=1e-3):
        ddq = pin.aba(self.model, self.data, self.q, self.dq, tau - 0.2 * self.dq)
        self.dq = self.dq + dt * ddq
        self.q = self.q + dt * self.dq


def pct(a, q: float) -> float:
    return float(np.percentile(np.asarray(a, dtype=float), q)) if len(a) else float("nan")


_CAL_A = np.random.default_rng(0).random((6, 6))
_CAL_V = np.ones(6)


def fixed_work() -> float:
    """The machine's own noise: the same small numpy calls every time (~60 us here, a tick's size).

    Its p99 / p50 in the same loop as the ticks says how much of the tick's p99 is the host
    (preemption, cache and frequency noise of a shared VM) rather than the tick's code paths."""
    s = 0.0
    for _ in range(40):
        s += float((_CAL_A @ _CAL_V).sum())
    return s


def measure_compute(n_ticks: int, warmup: int = 500) -> dict:
    ctrl = EdgeController()
    shadow = EdgeController()  # same inputs, its kinematics updated outside the timer
    skin = shadow.kinematics
    skin.update = lambda q, dq, coriolis=None: (
        skin
    )  # the instance attribute shadows the method: step() reuses the update
    oracle = EdgeController(gains=GICGains(compiled=False))  # the same, with the law's numpy oracle
    okin = oracle.kinematics
    okin.update = lambda q, dq, coriolis=None: okin
    L = ctrl.safety.limits
    bounds = (L.target_pos_max, L.target_rot_max), (L.moment_max, L.force_max)
    laws = GICController(GICGains(), *bounds), GICController(GICGains(compiled=False), *bounds)
    osc = RobosuiteOSCPort()
    plant = Plant(HOME_Q)
    fk = FR3Kinematics()
    hold = 300  # ms of hold before the first chunk
    total = hold + warmup + n_ticks
    path = None
    observed: dict[int, tuple[int, np.ndarray]] = {}
    keys = ("tick", "osc", "tick_law", "osc_law", "kin", "osc_update", "fixed", "tick_law_oracle", "gic_law")
    rec = {k: np.zeros(n_ticks) for k in (*keys, "gic_law_oracle", "tick_oracle")}
    offers, switches, modes = [], [], set()
    goal = fk.forward(plant.q)
    seq = 0
    for i in range(total):
        t = i * MS
        q, dq = plant.q, plant.dq
        if i == hold:
            path = TrackingPath(fk.forward(q))
        if path is not None and i % CHUNK_EVERY_MS == CHUNK_EVERY_MS - LATENCY_MS:
            observed[i] = (t, fk.forward(q))  # what the policy observes
        if path is not None and i - LATENCY_MS in observed:
            obs_ns, start = observed.pop(i - LATENCY_MS)
            chunk = build_chunk(seq, obs_ns, start, path, (obs_ns - hold * MS) * 1e-9)
            seq += 1
            a = time.perf_counter_ns()
            prepared = ctrl.prepare_chunk(chunk, t)  # on the receiving thread in the service
            b = time.perf_counter_ns()
            reason = ctrl.offer_chunk(prepared, t)  # on the loop's thread
            offers.append(time.perf_counter_ns() - a)
            switches.append(time.perf_counter_ns() - b)
            assert reason is None and shadow.offer_chunk(chunk, t) is None, reason
            assert oracle.offer_chunk(chunk, t) is None
        osc.set_goal(goal)
        if i % 2:
            a = time.perf_counter_ns()
            out = ctrl.step(q, dq, t)
            b = time.perf_counter_ns()
            osc.step(q, dq)
            c = time.perf_counter_ns()
            tick_ns, osc_ns = b - a, c - b
        else:
            a = time.perf_counter_ns()
            osc.step(q, dq)
            b = time.perf_counter_ns()
            out = ctrl.step(q, dq, t)
            c = time.perf_counter_ns()
            tick_ns, osc_ns = c - b, b - a
        a = time.perf_counter_ns()
        FR3Kinematics.update(skin, q, dq)
        b = time.perf_counter_ns()
        out2 = shadow.step(q, dq, t)
        c = time.perf_counter_ns()
        osc.update(q, dq)
        d = time.perf_counter_ns()
        osc.run_controller()
        e = time.perf_counter_ns()
        fixed_work()
        f = time.perf_counter_ns()
        assert np.array_equal(out.tau, out2.tau)  # the shadow really ran the same ticks
        f1 = time.perf_counter_ns()
        FR3Kinematics.update(okin, q, dq)
        g = time.perf_counter_ns()
        out3 = oracle.step(q, dq, t)
        h = time.perf_counter_ns()
        assert np.abs(out3.tau - out.tau).max() <= 1e-9  # the Python forms give the same torque
        law = [0, 0]
        ref = shadow.last_reference
        if ref is not None:
            for n, gic in enumerate(laws):
                g0 = time.perf_counter_ns()
                gic.compute_torque(skin, ref, 1e-3)
                law[n] = time.perf_counter_ns() - g0
        j = i - hold - warmup
        if j >= 0:
            for key, v in (
                ("tick", tick_ns),
                ("osc", osc_ns),
                ("kin", b - a),
                ("tick_law", c - b),
                ("osc_update", d - c),
                ("osc_law", e - d),
                ("fixed", f - e),
                ("tick_law_oracle", h - g),
                ("tick_oracle", h - f1),
                ("gic_law", law[0]),
                ("gic_law_oracle", law[1]),
            ):
                rec[key][j] = v * 1e-3
            modes.add(out.mode)
        goal = out.reference.pose if out.reference is not None else goal
        plant.step(out.tau)
    # Free space: the TCP should sit near the virtual target p_v = p_d + R_d d_p (d as the safety layer left it).
    ref = ctrl.last_reference
    p_v = ref.pose[:3, 3] + ref.pose[:3, :3] @ ref.displacement[3:]
    err = np.linalg.norm(fk.forward(plant.q)[:3, 3] - p_v)
    res = {f"{k}_p{p}_us": round(pct(v, p), 1) for k, v in rec.items() for p in (50, 99)}
    res["offer_p50_us"] = round(pct(np.array(offers) * 1e-3, 50), 1)
    res["switch_p50_us"] = round(pct(np.array(switches) * 1e-3, 50), 1)
    res["compute_ticks"] = n_ticks
    res["compute_modes"] = sorted(modes)
    res["compute_clamps"] = dict(ctrl.safety.clamps)
    res["compute_final_ref_error_mm"] = round(float(err) * 1e3, 2)
    return res


# -- part 3 and 4: the realtime loop ----------------------------------------------------------------


class ChunkFeeder(threading.Thread):
    """Delivers pre-encoded chunks to a loop when the backend clock reaches each one's arrival time.

    It decodes each payload first (the service's zenoh callback does that), then queues it.
    """

    def __init__(self, loop: ControlLoop, payloads: list[tuple[int, bytes]]):
        super().__init__(daemon=True, name="chunk-feeder")
        self.loop, self.payloads = loop, payloads
        self.stop_event = threading.Event()
        self.delivered = 0

    def run(self) -> None:
        backend = self.loop.backend
        for arrive_ns, payload in self.payloads:
            # Sleep until about the arrival (sim time runs at wall speed here), then poll finely:
            # this thread wakes a few times per chunk, as a zenoh callback does once per chunk.
            while (left_s := (arrive_ns - backend.now_ns()) * 1e-9) > 0.0:
                if self.stop_event.wait(max(left_s - 0.002, 0.0005)):
                    return
            self.loop.offer_chunk(codec.decode(payload, MotionChunk))
            self.delivered += 1


def plan_payloads(T0: np.ndarray, s0_ns: int, seconds: float, horizon: int = T_STEPS) -> list[tuple[int, bytes]]:
    """Chunks along a TrackingPath from T0, planned open loop (start = the path at the obs time)."""
    path = TrackingPath(T0)
    out = []
    n = int(seconds * 1000 / CHUNK_EVERY_MS) + 1
    for j in range(n):
        arrive = s0_ns + (j * CHUNK_EVERY_MS + 10) * MS
        obs = arrive - LATENCY_MS * MS
        t_obs = (obs - s0_ns) * 1e-9
        out.append((arrive, codec.encode(build_chunk(j, obs, path.pose(t_obs), path, t_obs, horizon))))
    return out


def run_realtime(backend, seconds: float, warmup_s: float = 1.0, T0_of=None, horizon: int = T_STEPS) -> dict:
    """Warm up in hold, then run `seconds` of the realtime loop with chunks and return its statistics."""
    ctrl = EdgeController()
    ControlLoop(backend, ctrl, clock="realtime").run(max_ticks=int(warmup_s * 1000))
    n = int(seconds * 1000)
    loop = ControlLoop(backend, ctrl, clock="realtime", window=n + 1)
    T0 = T0_of() if T0_of is not None else ctrl.kinematics.forward(loop.backend.read().q)
    s0 = backend.now_ns()
    feeder = ChunkFeeder(loop, plan_payloads(T0, s0, seconds, horizon))
    feeder.start()
    w0 = time.perf_counter()
    try:
        loop.run(max_ticks=n)
    finally:
        wall = time.perf_counter() - w0
        feeder.stop_event.set()
        feeder.join(1.0)
    s = loop.stats()
    periods = max(s.ticks - 1, 1)
    # Misses on the ticks that take a chunk in (arrivals 10 ms after each 100 ms mark, queued for the next tick).
    late = np.nonzero(loop._period_ns[: s.ticks] > loop.miss_ns)[0]
    near_chunk = int(np.sum((late % CHUNK_EVERY_MS >= 10) & (late % CHUNK_EVERY_MS <= 13)))
    return {
        "ticks": s.ticks,
        "period_p50_us": round(s.period_p50_us, 1),
        "period_p99_us": round(s.period_p99_us, 1),
        "period_max_us": round(float(loop._period_ns.max()) * 1e-3, 1),
        "jitter_us": round(s.jitter_us, 1),
        "deadline_misses": s.deadline_misses,
        "misses_near_chunk": near_chunk,
        "miss_rate": round(s.deadline_misses / periods, 5),
        "tick_p50_us": round(s.tick_p50_us, 1),
        "tick_p99_us": round(s.tick_p99_us, 1),
        "ticks_lost": max(0, int(round(wall * 1000)) - s.ticks),
        "wall_s": round(wall, 3),
        "chunks_accepted": s.chunks_accepted,
        "chunks_rejected": s.chunks_rejected,
        "mode": ctrl.safety.mode,
        "faults": list(ctrl.safety.faults),
    }


def measure_inproc(seconds: float, horizon: int = T_STEPS) -> dict:
    from services.controller.backends import SimInprocBackend

    backend = SimInprocBackend("erase", 0, cameras=())
    try:
        return run_realtime(backend, seconds, horizon=horizon)
    finally:
        backend.close()


def measure_safety() -> dict:
    """The safety scenarios of the tests (tests/safety_scenarios.py), their figures."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    import safety_scenarios as sc

    out: dict = {}
    stream = sc.clamp_stream()
    walked = sc.clamp_stream(walk_m=0.05)
    out.update(
        {
            "clamp_stream_peak_speed_mps": round(stream.peak_speed_mps, 4),
            "clamp_stream_peak_force_n": round(stream.peak_force_n, 1),
            "clamp_stream_safety_stop": stream.safety_stop or None,
            "walked_stream_peak_speed_mps": round(walked.peak_speed_mps, 4),
            "walked_stream_peak_force_n": round(walked.peak_force_n, 1),
            "walked_stream_safety_stop": walked.safety_stop or None,
        }
    )
    for tank in (True, False):
        r = sc.pump_schedule(tank)
        name = "tank" if tank else "notank"
        out[f"energy_injected_{name}_j"] = round(r.peak_mechanical_j - r.initial_mechanical_j, 3)
        out[f"energy_drawn_{name}_j"] = round(r.injected_j, 2)
    out["energy_tank_bound_j"] = r.tank_bound_j
    zetas: dict = {}
    for form in ("critical", "unit-mass"):
        for axis in range(6):
            zetas[(form, axis)] = sc.step_response(axis, form)
    crit = [zetas[("critical", a)] for a in range(6)]
    unit = [zetas[("unit-mass", a)] for a in range(6)]
    out.update(
        {
            "zeta_min": round(min(z["zeta"] for z in crit), 3),
            "zeta_max": round(max(z["zeta"] for z in crit), 3),
            "overshoot_max": round(max(z["overshoot"] for z in crit), 4),
            "zeta_unit_mass_min": round(min(z["zeta"] for z in unit), 3),
            "zeta_unit_mass_max": round(max(z["zeta"] for z in unit), 3),
            "overshoot_unit_mass_max": round(max(z["overshoot"] for z in unit), 4),
            "zeta_per_axis": [round(z["zeta"], 3) for z in crit],
            "zeta_unit_mass_per_axis": [round(z["zeta"], 3) for z in unit],
        }
    )
    return out


def measure_fr3(seconds: float, warmup_s: float = 1.0) -> tuple[dict | None, str]:
    """The `fr3` backend's loop process (fr3.Fr3LoopProcess) against franky-sim, or (None, why not).

    The backend is self-paced (readOnce blocks until the server's next state), so the period is the
    robot's cadence as this loop sees it; deadline misses are loop.py's (period > 1.5 ms). The loop
    runs in its own process and reports `LoopStats` over its last 1000 ticks in its 10 Hz status, so
    percentiles come per 1 s window (the windows ending at ticks 2000, 3000, ...: disjoint, after
    the warm-up): p50 and p99 are the medians over windows, `fr3_period_p99_max_us` the worst window.
    The miss rate is exact (the loop's cumulative counter). A policy in this process sends a chunk
    every 100 ms (wall) planned from the latest telemetry, stamped with the robot clock.
    """
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from fixtures.franky import FrankySimUnavailable, franky_sim_missing, start_franky_sim

    from services.controller.fr3 import Fr3LoopConfig, Fr3LoopProcess
    from shared.fr3_loop import LoopStatus

    if (why := franky_sim_missing()) is not None:
        return None, why
    warm, n = int(warmup_s * 1000), int(seconds * 1000)
    try:
        server = start_franky_sim()
    except FrankySimUnavailable as exc:
        return None, str(exc)
    loop = None
    try:
        addr = server.addr
        loop = Fr3LoopProcess(Fr3LoopConfig(robot_ip=addr, max_ticks=warm + n))
        ready = loop.start()
        fk = FR3Kinematics()
        path, s0, seq, windows = None, None, 0, {}
        next_chunk = time.monotonic() + warmup_s
        while loop.ended is None:
            for msg in loop.poll(0.01):
                if isinstance(msg, LoopStatus) and msg.stats.ticks % 1000 == 0:
                    windows[msg.stats.ticks] = msg.stats
            if loop.ended is None and not loop.proc.is_alive():
                break
            if time.monotonic() >= next_chunk and loop.state is not None:
                next_chunk += CHUNK_EVERY_MS * 1e-3
                st = loop.state
                if path is None:
                    path, s0 = TrackingPath(fk.forward(ready.q)), st.stamp_ns
                chunk = build_chunk(seq, st.stamp_ns, st.tcp, path, (st.stamp_ns - s0) * 1e-9)
                loop.offer_chunk(chunk)
                seq += 1
        end = loop.ended
        if end is None or end.fault or end.status is None:
            return None, f"fr3 loop ended with a fault: {end.fault if end else None}"
        s = end.status.stats
        base = windows.get(warm)
        measured = [w for t, w in windows.items() if t > warm + 999]
        if base is None or not measured:
            return None, f"fr3 loop reported too few status windows ({sorted(windows)})"
        ticks = s.ticks - base.ticks
        misses = s.deadline_misses - base.deadline_misses
        return {
            "ticks": ticks,
            "windows": len(measured),
            "period_p50_us": round(float(np.median([w.period_p50_us for w in measured])), 1),
            "period_p99_us": round(float(np.median([w.period_p99_us for w in measured])), 1),
            "period_p99_max_us": round(max(w.period_p99_us for w in measured), 1),
            "tick_p99_us": round(float(np.median([w.tick_p99_us for w in measured])), 1),
            "deadline_misses": misses,
            "miss_rate": round(misses / max(ticks, 1), 5),
            "late_reads": end.status.late_reads,
            "chunks_accepted": s.chunks_accepted,
            "chunks_rejected": s.chunks_rejected,
            "mode": end.status.law.mode,
        }, ""
    except Exception as exc:
        return None, f"fr3 backend failed: {type(exc).__name__}: {exc}"
    finally:
        if loop is not None:
            loop.stop()
        server.stop()


# -- start-up ---------------------------------------------------------------------------------------

_STARTUP = """
import time
t0 = time.perf_counter()
import numpy as np
from services.controller.core import EdgeController
from shared.fr3 import HOME_Q
c = EdgeController()
c.step(np.array(HOME_Q), np.zeros(7), 0)
t1 = time.perf_counter()
c.step(np.array(HOME_Q), np.zeros(7), 1_000_000)
print(t1 - t0, time.perf_counter() - t1)
"""


def measure_startup() -> dict:
    """A fresh process up to its first tick (import, EdgeController, one step), with numba's cache
    cold (an empty NUMBA_CACHE_DIR: everything compiles) and then warm (the same directory: loaded)."""
    import subprocess
    import tempfile

    out: dict = {}
    root = str(Path(__file__).resolve().parents[1])
    with tempfile.TemporaryDirectory(prefix="compvla-numba-bench-") as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": root}
        for name in ("cold", "warm"):
            r = subprocess.run(
                [sys.executable, "-c", _STARTUP], env=env, cwd=root, capture_output=True, text=True, timeout=900
            )
            if r.returncode != 0:
                raise RuntimeError(f"start-up ({name} cache) failed: {r.stderr[-2000:]}")
            first, second = (float(v) for v in r.stdout.split()[-2:])
            out[f"startup_{name}_cache_s"] = round(first, 2)
            out[f"startup_{name}_second_tick_ms"] = round(second * 1e3, 3)
    return out


# -- main ---------------------------------------------------------------------------------------------


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="~3000 compute ticks, 3 s realtime loops")
    args = p.parse_args()
    n_ticks = 3000 if args.quick else 20000
    rt_s = 3.0 if args.quick else 10.0
    result: dict = {"quick": args.quick, "load1_start": round(os.getloadavg()[0], 2), "cpus": os.cpu_count()}

    check_osc_port()
    c = measure_compute(n_ticks)
    ratio = c["tick_p99_us"] / c["osc_p99_us"]
    say(
        f"tick (EdgeController.step, kinematics update included), {n_ticks} ticks: "
        f"p50 {c['tick_p50_us']} us, p99 {c['tick_p99_us']} us"
    )
    say(
        f"robosuite OSC_POSE port (numpy, no numba; pinocchio update included), same states: "
        f"p50 {c['osc_p50_us']} us, p99 {c['osc_p99_us']} us; tick/OSC p99 ratio {ratio:.2f}"
    )
    say(
        f"  without the update: tick law+safety p50 {c['tick_law_p50_us']} / p99 {c['tick_law_p99_us']} us, "
        f"OSC run_controller p50 {c['osc_law_p50_us']} / p99 {c['osc_law_p99_us']} us"
    )
    say(
        f"  the whole tick in its Python forms (GICGains(compiled=False), kinematics included), same states: "
        f"p50 {c['tick_oracle_p50_us']} / p99 {c['tick_oracle_p99_us']} us (compiled: p50 {c['tick_p50_us']} / "
        f"p99 {c['tick_p99_us']} us)"
    )
    say(
        f"  the Python forms in place of the compiled tick: tick law+safety p50 "
        f"{c['tick_law_oracle_p50_us']} / p99 {c['tick_law_oracle_p99_us']} us; the law alone (compute_torque) "
        f"compiled p50 {c['gic_law_p50_us']} / p99 {c['gic_law_p99_us']} us, oracle p50 "
        f"{c['gic_law_oracle_p50_us']} / p99 {c['gic_law_oracle_p99_us']} us"
    )
    say(
        f"  updates alone: FR3Kinematics.update p50 {c['kin_p50_us']} / p99 {c['kin_p99_us']} us, "
        f"OSC pinocchio update p50 {c['osc_update_p50_us']} / p99 {c['osc_update_p99_us']} us; "
        f"offer_chunk p50 {c['offer_p50_us']} us (on the loop's thread: {c['switch_p50_us']} us)"
    )
    noise = c["fixed_p99_us"] / c["fixed_p50_us"]
    say(
        f"  the host's noise: a fixed workload in the same loop, p50 {c['fixed_p50_us']} / p99 "
        f"{c['fixed_p99_us']} us (p99/p50 {noise:.2f}; the tick's {c['tick_p99_us'] / c['tick_p50_us']:.2f})"
    )
    say(
        f"  modes {c['compute_modes']}, clamps {c['compute_clamps']}, "
        f"final TCP to virtual target {c['compute_final_ref_error_mm']} mm"
    )
    result.update(
        {
            "tick_p50_us": c["tick_p50_us"],
            "tick_p99_us": c["tick_p99_us"],
            "osc_p50_us": c["osc_p50_us"],
            "osc_p99_us": c["osc_p99_us"],
            "ratio_p99_vs_osc": round(ratio, 3),
            "tick_law_p50_us": c["tick_law_p50_us"],
            "tick_law_p99_us": c["tick_law_p99_us"],
            "osc_law_p50_us": c["osc_law_p50_us"],
            "osc_law_p99_us": c["osc_law_p99_us"],
            "ratio_law_p99_vs_osc_law": round(c["tick_law_p99_us"] / c["osc_law_p99_us"], 3),
            "tick_oracle_p50_us": c["tick_oracle_p50_us"],
            "tick_oracle_p99_us": c["tick_oracle_p99_us"],
            "tick_law_oracle_p50_us": c["tick_law_oracle_p50_us"],
            "tick_law_oracle_p99_us": c["tick_law_oracle_p99_us"],
            "gic_law_p50_us": c["gic_law_p50_us"],
            "gic_law_p99_us": c["gic_law_p99_us"],
            "gic_law_oracle_p50_us": c["gic_law_oracle_p50_us"],
            "gic_law_oracle_p99_us": c["gic_law_oracle_p99_us"],
            "kin_update_p50_us": c["kin_p50_us"],
            "osc_update_p50_us": c["osc_update_p50_us"],
            "offer_chunk_p50_us": c["offer_p50_us"],
            "offer_on_loop_p50_us": c["switch_p50_us"],
            "fixed_work_p50_us": c["fixed_p50_us"],
            "fixed_work_p99_us": c["fixed_p99_us"],
            "host_p99_over_p50": round(noise, 2),
            "tick_p99_over_p50": round(c["tick_p99_us"] / c["tick_p50_us"], 2),
            "compute_ticks": n_ticks,
            "tick_p50_minus_kin_us": round(c["tick_p50_us"] - c["kin_p50_us"], 1),
        }
    )

    st = measure_startup()
    say(
        f"start-up to the first tick (fresh process): cold numba cache {st['startup_cold_cache_s']} s, warm "
        f"{st['startup_warm_cache_s']} s (the next tick {st['startup_warm_second_tick_ms']} ms)"
    )
    result.update(st)

    r = measure_inproc(rt_s)
    say(
        f"sim-inproc realtime 1 kHz, {r['ticks']} ticks ({r['wall_s']} s): period p50 {r['period_p50_us']} us, "
        f"p99 {r['period_p99_us']} us, max {r['period_max_us']} us; deadline misses (period > "
        f"{MISS_FACTOR} ms) {r['deadline_misses']} = {r['miss_rate'] * 100:.2f}% ({r['misses_near_chunk']} on "
        f"chunk-arrival ticks); ticks lost {r['ticks_lost']}; "
        f"loop's tick p50 {r['tick_p50_us']} / p99 {r['tick_p99_us']} us; chunks {r['chunks_accepted']} "
        f"accepted, {r['chunks_rejected']} rejected; mode {r['mode']} {r['faults'] or ''}"
    )
    result.update(
        {
            "inproc_period_p50_us": r["period_p50_us"],
            "inproc_period_p99_us": r["period_p99_us"],
            "inproc_period_max_us": r["period_max_us"],
            "inproc_miss_rate": r["miss_rate"],
            "inproc_ticks_lost": r["ticks_lost"],
            "inproc_tick_p99_us": r["tick_p99_us"],
            "inproc_misses": r["deadline_misses"],
            "inproc_misses_near_chunk": r["misses_near_chunk"],
        }
    )

    r = measure_inproc(rt_s, horizon=MAX_HORIZON)
    say(
        f"sim-inproc realtime with T = {MAX_HORIZON} chunks at 10 Hz: deadline misses {r['deadline_misses']} = "
        f"{r['miss_rate'] * 100:.2f}%, period p99 {r['period_p99_us']} us, max {r['period_max_us']} us; chunks "
        f"{r['chunks_accepted']} accepted, {r['chunks_rejected']} rejected"
    )
    result.update(
        {"inproc_miss_rate_large_chunks": r["miss_rate"], "inproc_period_max_us_large_chunks": r["period_max_us"]}
    )

    t0 = time.perf_counter()
    sf = measure_safety()
    say(
        f"safety: d-clamp stream peak speed {sf['clamp_stream_peak_speed_mps']} m/s, peak force "
        f"{sf['clamp_stream_peak_force_n']} N (safety stop: {sf['clamp_stream_safety_stop']}); walked "
        f"{sf['walked_stream_peak_speed_mps']} m/s, {sf['walked_stream_peak_force_n']} N; adversarial k/d: arm "
        f"energy +{sf['energy_injected_tank_j']} J with the tank (bound {sf['energy_tank_bound_j']} J), "
        f"+{sf['energy_injected_notank_j']} J without; damping ratios (critical) {sf['zeta_per_axis']}, "
        f"(unit-mass) {sf['zeta_unit_mass_per_axis']} ({time.perf_counter() - t0:.0f} s)"
    )
    result.update(sf)

    f, why = measure_fr3(rt_s)
    if f is None:
        say(f"fr3 (franky-sim): not measured: {why}")
        result.update({"fr3_period_p99_us": None, "fr3_miss_rate": None, "fr3_note": why})
    else:
        say(
            f"fr3 via franky-sim (loop process, self-paced), {f['ticks']} ticks: period p50 {f['period_p50_us']} "
            f"us, p99 {f['period_p99_us']} us (median of {f['windows']} 1 s windows; worst window "
            f"{f['period_p99_max_us']} us); deadline misses {f['deadline_misses']} = {f['miss_rate'] * 100:.2f}%; "
            f"readOnce late reads {f['late_reads']}; loop's tick p99 {f['tick_p99_us']} us; chunks "
            f"{f['chunks_accepted']} accepted, {f['chunks_rejected']} rejected; mode {f['mode']}"
        )
        result.update(
            {
                "fr3_period_p50_us": f["period_p50_us"],
                "fr3_period_p99_us": f["period_p99_us"],
                "fr3_period_p99_max_us": f["period_p99_max_us"],
                "fr3_miss_rate": f["miss_rate"],
                "fr3_late_reads": f["late_reads"],
                "fr3_tick_p99_us": f["tick_p99_us"],
            }
        )
    result["load1_end"] = round(os.getloadavg()[0], 2)
    say(
        f"load average (1 min) {result['load1_start']} at start, {result['load1_end']} at the end, "
        f"{result['cpus']} CPUs"
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
