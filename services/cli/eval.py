"""`compvla eval`: evaluate policies on the sim tasks, in-process and in lockstep.

    compvla eval --task erase --policy scripted --episodes 10 --seed 0 [--ablation position] [--perturb] [--json]
    compvla eval --table --policy scripted --policy compvla:CKPT --episodes 20 --out DIR

One process, sim time only: the MuJoCo scene (services/sim/env.py `SimEnv`), the controller's
`EdgeController` (GIC + scheduler + safety layer, the code `compvla-controller` runs) stepped
by its `ControlLoop` in lockstep at 1 kHz of sim time through the in-process sim backend, and
the policy backend (services/policy: `scripted`, `replay:DATASET`, `compvla:DIR`, `pi0:DIR`)
called in the same process every chunk period (0.1 s of sim time; with `--period S`, as
`compvla-policy serve --period`, every S s, the controller going on along the last chunk
between two) with an observation built from the sim (RobotState, the camera frames the policy
needs, the task's instruction, the SceneObjects the sim publishes on …/scene/objects). A
chunk is stamped with the sim time of its observation; inference takes no sim time (the
latency the streaming service adds is not modelled here). An ablation
(services/policy/ablations.py) rewrites the chunk's k and d as `compvla-policy serve --ablation` does.

An episode ends when the sim decides it (success, the task's own failure, its time limit, the
emulated FR3 safety stop), when the controller faults (its faults latch: nothing moves after),
when a replayed demonstration is over, after `--max-seconds` of sim time, or on a policy error.
Per episode: success, the task metric (erased fraction for erase), safety stop, the reason,
peak TCP force (100 Hz), the largest torque step between two ticks, and a 10 Hz profile of
force, stiffness and displacement (the references the law tracked, after the safety layer; k
as the diagonal in the compliance frames, first axis along d; d in the TCP frame).

Replayed demonstrations: evaluation episode i of a task replays the dataset's demonstration
i mod N of that task in its own scene seed (services/policy/replay.py). `--perturb` displaces
episode i's scene within its task's declared uncertainty (`SimEnv(perturb=i)`: the task's
`uncertain` parameters re-drawn, the arm's start and the demonstration unchanged), what a
learned policy's pose error does to a trajectory that is executed as it was demonstrated.
`--shift NAME=DELTA` instead displaces named declared parameters by exact amounts
(`SimEnv(shift=...)`, `Task.shift`): a sensitivity sweep's deterministic perturbation.

Failure modes (`FAILURE_MODES`, counted per run): the robot's safety stop or the task's own
"pressed too hard"; lost contact (the policy meant to press, by its own k and d before any
ablation, and felt no contact most of that time); timeout; other.

`--table` runs every task for every policy given (the paper's Table 1, success rate; erase
reports the erased fraction) and its two ablations (Table 2: erase with the CompVLA outputs,
without the virtual displacement, as stiff position control; Table 3: pivot with variable
vs fixed K, under both readings: d kept, and the force kept). A policy that has no plan for a
task (the scripted operator) shows n/a there.

With `--out DIR`: results.json (every run and episode), profiles/*.csv (10 Hz, one per
episode) and plots/*.png (success per method and task; force, stiffness and displacement of
each run's first episode) when matplotlib is installed (`pip install matplotlib`, in the
`dev` and `all` extras). With `--json` the last stdout line is one JSON object of the figures.

Resuming: with `--out DIR` every finished episode is appended to DIR/episodes.jsonl at once, and
a run into the same DIR with the same `--perturb` (or `--shift`), `--period` and `--max-seconds`
takes the episodes recorded there (policy spec, task, ablation and seed match) instead of running them again, so an
interrupted grid goes on where it stopped. A line cut off by a crash is dropped with a warning
(that episode runs again); a journal written with other options is refused.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from shared.episode import ANCHOR_MODES, PolicyBackend
from shared.messages import CHUNK_DT_S

# A new chunk every chunk step, as `compvla-policy serve`, counted in the loop's 1 kHz ticks.
CHUNK_PERIOD_TICKS = round(CHUNK_DT_S * 1000)
PEAK_EVERY_TICKS = 10  # peak force at 100 Hz, the rate of RobotState (what the gateway's peak sees)
# Failure modes, counted separately per run: the paper's two for position control (pressing into a
# safety stop, losing contact), the time running out, anything else. "safety_stop" is the robot's
# reflex or the task's own "pressed too hard"; "lost_contact" an episode that, while its policy
# meant to press (the policy's own k_1 |d| >= INTENT_N before any ablation), felt a contact force
# of CONTACT_N or more less than KEPT_CONTACT of that time; "timeout" the task's or the eval's
# time limit, or a replayed demonstration that ran out.
FAILURE_MODES = ("safety_stop", "lost_contact", "timeout", "other")
INTENT_N = 2.0  # N
CONTACT_N = 1.0  # N
KEPT_CONTACT = 0.5
CONTACT_RICH = ("erase", "pivot", "cup_dispense")
ERASE_ABLATIONS = ("none", "no_virtual", "position")
PIVOT_ABLATIONS = ("none", "fixed_k", "fixed_k_force")  # Table 3 under both readings of Fixed K
ABLATION_TITLES = {
    "none": "predicted k, d (none)",
    "no_virtual": "w/o virtual (no_virtual)",
    "position": "position control (position)",
    "fixed_k": "fixed K (fixed_k)",
    "fixed_k_force": "fixed K, predicted force (fixed_k_force)",
}
PROFILE_COLUMNS = (
    ["t_s"]
    + [f"{n}" for n in ("tx", "ty", "tz", "fx", "fy", "fz")]
    + ["f_norm"]
    + ["kR_1", "kR_2", "kR_3", "kp_1", "kp_2", "kp_3"]  # diagonal k in the compliance frames (axis 1 along d)
    + [f"d_{a}" for a in ("rx", "ry", "rz", "x", "y", "z")]
    + ["x", "y", "z", "metric"]
)


class EvalError(ValueError):
    """A clear, user-facing reason the evaluation cannot run."""


# --- results ----------------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    metric: float
    safety_stop: bool
    reason: str
    peak_force_n: float
    max_torque_step_nm: float
    sim_s: float
    wall_s: float
    chunks: int
    demonstration: int | None = None  # dataset episode_index of a replay
    failure_mode: str = ""  # one of FAILURE_MODES for a failed episode, "" for a success
    contact_kept: float | None = None  # fraction of the time meant to press that had contact
    perturbation: dict[str, list[float]] = field(default_factory=dict)  # name -> [seed's, perturbed]
    profile: list[list[float]] = field(default_factory=list, repr=False)  # rows of PROFILE_COLUMNS at 10 Hz

    def record(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("profile")
        return d


@dataclass
class RunResult:
    task: str
    policy: str
    ablation: str
    episodes: list[EpisodeResult] = field(default_factory=list)
    unsupported: str = ""  # why the policy did not run this task (n/a)

    @property
    def n(self) -> int:
        return len(self.episodes)

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / self.n if self.n else float("nan")

    @property
    def metric_mean(self) -> float:
        """The erased fraction for erase, the success rate elsewhere (the paper's Table 1 figure)."""
        if not self.n:
            return float("nan")
        if self.task == "erase":
            return float(np.mean([e.metric for e in self.episodes]))
        return self.success_rate

    @property
    def safety_stops(self) -> int:
        return sum(e.safety_stop for e in self.episodes)

    @property
    def failure_modes(self) -> dict[str, int]:
        counts = Counter(e.failure_mode for e in self.episodes if not e.success)
        return {mode: counts.get(mode, 0) for mode in FAILURE_MODES}

    def summary(self) -> dict[str, Any]:
        """The figures of `--json`: exactly these keys."""
        return {
            "task": self.task,
            "policy": self.policy,
            "ablation": self.ablation,
            "episodes": self.n,
            "success_rate": _num(self.success_rate),
            "metric_mean": _num(self.metric_mean),
            "safety_stops": self.safety_stops,
            "failure_modes": self.failure_modes,
        }

    def record(self) -> dict[str, Any]:
        reasons = Counter(e.reason for e in self.episodes if not e.success)
        peaks = [e.peak_force_n for e in self.episodes]
        return {
            **self.summary(),
            "unsupported": self.unsupported,
            "failure_reasons": dict(reasons),
            "peak_force_mean_n": _num(float(np.mean(peaks))) if peaks else None,
            "peak_force_max_n": _num(float(np.max(peaks))) if peaks else None,
            "max_torque_step_nm": _num(max((e.max_torque_step_nm for e in self.episodes), default=0.0)),
            "per_episode": [e.record() for e in self.episodes],
        }


def failure_mode(reason: str, safety_stop: bool, contact_kept: float | None) -> str:
    """The failure mode (FAILURE_MODES) of a failed episode from its reason and contact record."""
    if safety_stop or reason.startswith(("safety_stop", "pressed too hard")):
        return "safety_stop"
    if contact_kept is not None and contact_kept < KEPT_CONTACT:
        return "lost_contact"
    if reason.startswith(("timeout", "replay ended")):
        return "timeout"
    return "other"


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 4)


# --- policies ---------------------------------------------------------------------------------


def load_policy(spec: str, device: str | None = None, anchor: str = "measured") -> PolicyBackend:
    """The policy backend of `spec` (services/policy/serve.py `load_backend`, the one spec parser),
    or an EvalError saying what is wrong with it."""
    from services.policy.serve import load_backend

    try:
        return load_backend(spec, device, anchor)
    except ImportError as exc:
        raise EvalError(f"policy {spec} needs the policy stack (pip install 'compvla[policy]'): {exc}") from exc
    except ValueError as exc:
        raise EvalError(str(exc)) from exc


def period_ticks(period_s: float) -> int:
    """`--period` in the loop's 1 ms ticks: positive, a whole number of ticks, and within the
    longest chunk a message may carry (past the policy's own chunk, 2.5 s for the presets, the
    controller holds at its end until the next comes)."""
    from shared.messages import MAX_HORIZON

    ticks = round(period_s * 1000) if math.isfinite(period_s) else 0
    if not (ticks >= 1 and abs(period_s * 1000 - ticks) < 1e-6):
        raise EvalError(f"--period must be a positive whole number of 1 ms ticks, got {period_s}")
    if period_s > MAX_HORIZON * CHUNK_DT_S:
        raise EvalError(f"--period {period_s} s is longer than the longest chunk ({MAX_HORIZON * CHUNK_DT_S:g} s)")
    return ticks


# --- one episode ------------------------------------------------------------------------------


class EpisodeRunner:
    """Runs episodes of one policy backend; the EdgeController (and its kinematics) is built once."""

    def __init__(
        self,
        backend: PolicyBackend,
        spec: str,
        *,
        max_seconds: float | None = None,
        perturb: bool = False,
        shift: dict[str, float] | None = None,
        period_s: float = CHUNK_DT_S,
    ) -> None:
        from services.controller.core import EdgeController

        self.backend, self.spec = backend, spec
        self.max_seconds = max_seconds
        self.period_ticks = period_ticks(period_s)  # an inference every this many 1 kHz ticks
        self.perturb = perturb  # displace each episode's scene within its task's declared uncertainty
        self.shift = dict(shift or {})  # or displace named parameters by fixed amounts (`Task.shift`)
        self.controller = EdgeController()

    def run(
        self,
        task: str,
        seed: int,
        ablation: str = "none",
        *,
        episode: int = 0,
        on_tick=None,
        on_chunk=None,
    ) -> EpisodeResult:
        """One episode; `on_tick(env, loop, out)` is called after every tick and `on_chunk(chunk)`
        for every chunk offered (recording helpers: `--rrd`)."""
        from services.controller.backends import SimInprocBackend
        from services.controller.loop import ControlLoop
        from services.policy import ablations
        from services.sim.env import SimEnv
        from services.sim.model import SceneOptions
        from shared.episode import Observation, to_motion_chunk

        backend, ctrl = self.backend, self.controller
        demo = backend.select(episode, task)  # a replay's demonstration, with its scene seed
        demo_index = None
        if demo is not None:
            demo_index = demo.index
            if demo.seed is not None:
                seed = demo.seed
        # --perturb: the seed's scene (a replay's: its demonstration's) with the task's uncertain
        # parameters re-drawn, a different draw for every evaluation episode.
        size = backend.camera_size  # a model's training images' (width, height)
        env = SimEnv(
            task,
            seed,
            cameras=tuple(backend.cameras),
            perturb=episode if self.perturb else None,
            shift=self.shift or None,
            options=SceneOptions(width=size[0], height=size[1]) if size else None,
        )
        t_wall = time.perf_counter()
        try:
            ctrl.restart()
            loop = ControlLoop(SimInprocBackend(env=env), ctrl, clock="lockstep")
            instruction = env.task.instruction
            backend.start_episode(task, instruction, demo, seed=seed)
            limit = min(env.task.time_limit_s, self.max_seconds or math.inf)
            reason, seq, peak, max_step = "", 0, 0.0, 0.0
            prev_tau = np.zeros(7)
            profile: list[list[float]] = []
            intent_until, wanted, kept = -1, 0, 0  # ticks up to which the policy meant to press; samples
            while env.task.outcome.state == "running":
                if ctrl.safety.faults:
                    reason = f"controller fault: {ctrl.safety.faults[0]}"
                    break
                if env.time_s >= limit - 1e-9:
                    reason = f"timeout: eval limit {limit:g} s"
                    break
                if loop.ticks % self.period_ticks == 0:
                    state = env.state()
                    if backend.exhausted(state.stamp_ns):
                        reason = "replay ended: the demonstration is over"
                        break
                    images = {cam: env.render(cam).data for cam in backend.cameras}
                    obs = Observation(state, images, instruction, task, 0.0, env.scene())
                    try:
                        own = backend.infer(obs)
                        if _presses(own):
                            intent_until = loop.ticks + self.period_ticks
                        chunk = to_motion_chunk(
                            ablations.apply(ablation, own),
                            seq=seq,
                            stamp_ns=state.stamp_ns,
                            obs_stamp_ns=state.stamp_ns,
                            task_id=f"eval-{episode}",
                            policy=backend.policy_name(),
                        )
                    except Exception as exc:  # a policy error ends this episode, not the evaluation
                        reason = f"policy error: {type(exc).__name__}: {str(exc)[:300]}"
                        break
                    seq += 1
                    loop.offer_chunk(chunk)
                    if on_chunk is not None:
                        on_chunk(chunk)
                out_tick = loop.tick()
                step = float(np.abs(out_tick.tau - prev_tau).max())
                if step > max_step:
                    max_step = step
                prev_tau = out_tick.tau
                if loop.ticks % PEAK_EVERY_TICKS == 0:
                    w = env.robot.wrench_tcp()
                    f = math.sqrt(float(w[3] ** 2 + w[4] ** 2 + w[5] ** 2))
                    peak = max(peak, f)
                    if loop.ticks <= intent_until:
                        wanted += 1
                        kept += f >= CONTACT_N
                    if loop.ticks % CHUNK_PERIOD_TICKS == 0:
                        profile.append(_profile_row(env, out_tick, w, f))
                if on_tick is not None:
                    on_tick(env, loop, out_tick)
            w = env.robot.wrench_tcp()  # the last state too: a safety stop ends the episode between samples
            peak = max(peak, math.sqrt(float(w[3] ** 2 + w[4] ** 2 + w[5] ** 2)))
            o = env.task.outcome
            if o.state != "running":
                reason = o.reason or o.state
            success = o.state == "succeeded"
            safety_stop = bool(env.robot.reflex) or reason.startswith("safety_stop")
            contact_kept = kept / wanted if wanted else None
            return EpisodeResult(
                episode=episode,
                seed=int(seed),
                success=success,
                metric=float(o.metric),
                safety_stop=safety_stop,
                reason=reason,
                peak_force_n=round(peak, 3),
                max_torque_step_nm=round(max_step, 4),
                sim_s=round(env.time_s, 3),
                wall_s=round(time.perf_counter() - t_wall, 3),
                chunks=seq,
                demonstration=demo_index,
                failure_mode="" if success else failure_mode(reason, safety_stop, contact_kept),
                contact_kept=None if contact_kept is None else round(contact_kept, 3),
                perturbation={k: [round(a, 6), round(b, 6)] for k, (a, b) in env.perturbation.items()},
                profile=profile,
            )
        finally:
            env.close()


def _presses(plan) -> bool:
    """Whether a planned chunk (before any ablation) means to press now: the spring k_1 |d_p| of
    its first step (first compliance axis along d) is at least INTENT_N."""
    k, d = plan.stiffness, plan.displacement
    return float(k[0, 3]) * float(np.linalg.norm(d[0, 3:])) >= INTENT_N


def _profile_row(env, out, wrench: np.ndarray, f_norm: float) -> list[float]:
    ref = out.reference
    nan6 = [math.nan] * 6
    k = ref.stiffness.tolist() if ref is not None else nan6
    d = ref.displacement.tolist() if ref is not None else nan6
    p = env.robot.tcp_pose()[:3, 3]
    return [env.time_s, *wrench.tolist(), f_norm, *k, *d, *p.tolist(), float(env.task.outcome.metric)]


class EpisodeJournal:
    """OUT/episodes.jsonl: one finished episode a line, appended and flushed as it ends."""

    NAME = "episodes.jsonl"

    def __init__(self, out: Path, settings: dict[str, Any], progress=None):
        self.path = Path(out) / self.NAME
        self.settings = settings
        self.done: dict[tuple[str, str, str, int], EpisodeResult] = {}
        if self.path.is_file():
            self._load(progress or sys.stderr)

    def _load(self, progress) -> None:
        lines = self.path.read_text().splitlines()
        for n, line in enumerate(lines, 1):
            try:
                entry = json.loads(line)
                key = (entry["policy"], entry["task"], entry["ablation"], int(entry["episode"]["seed"]))
                settings = entry["settings"]
                episode = EpisodeResult(**entry["episode"])
            except (ValueError, KeyError, TypeError) as exc:
                if n == len(lines):  # the line a crash cut off: that episode runs again
                    print(f"compvla eval: {self.path}: dropping its cut-off last line ({exc})", file=progress)
                    self.path.write_text("".join(f"{x}\n" for x in lines[:-1]))
                    return
                raise EvalError(f"{self.path}: line {n} is not an episode record ({exc})") from None
            if settings != self.settings:
                raise EvalError(
                    f"{self.path} was recorded with {settings}, this run asks for {self.settings}: "
                    "give another --out, or the same options to resume it"
                )
            self.done[key] = episode

    def get(self, policy: str, task: str, ablation: str, seed: int) -> EpisodeResult | None:
        return self.done.get((policy, task, ablation, seed))

    def append(self, policy: str, task: str, ablation: str, episode: EpisodeResult) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        entry = {"policy": policy, "task": task, "ablation": ablation, "settings": self.settings,
                 "episode": asdict(episode)}  # fmt: skip
        with self.path.open("a") as f:
            f.write(json.dumps(entry) + "\n")
            f.flush()
        self.done[(policy, task, ablation, episode.seed)] = episode


# --- runs, tables -----------------------------------------------------------------------------


def run_policy(
    runner: EpisodeRunner,
    task: str,
    ablation: str,
    episodes: int,
    seed: int,
    *,
    progress=None,
    rrd=None,
    journal: EpisodeJournal | None = None,
) -> RunResult:
    """`rrd`: a directory to write an .rrd per episode into (services/viewer/episode.py);
    `journal`: episodes recorded there are taken, not run, and each new one is appended."""
    progress = progress or sys.stderr
    run = RunResult(task, runner.spec, ablation)
    reason = runner.backend.check_task(task)
    if not reason and ablation != "none" and not runner.backend.predicts_compliance:
        reason = "it predicts no compliance (executed stiff): nothing to ablate"
    if reason:
        run.unsupported = reason
        print(f"[{runner.spec} {task} {ablation}] n/a: {reason}", file=progress, flush=True)
        return run
    for i in range(episodes):
        recorded = journal.get(runner.spec, task, ablation, seed + i) if journal is not None else None
        if recorded is not None:
            run.episodes.append(recorded)
            print(f"[{runner.spec} {task} {ablation}] episode {i + 1}/{episodes} seed {seed + i}: recorded in "
                  f"{journal.path} ({'succeeded' if recorded.success else 'failed'}, metric {recorded.metric:.2f})",
                  file=progress, flush=True)  # fmt: skip
            continue
        hooks, rec = {}, None
        if rrd is not None:
            from services.viewer.episode import EpisodeRrd

            name = f"{_slug(runner.spec)}_{task}_{ablation}_ep{i:03d}"
            rec = EpisodeRrd(Path(rrd) / f"{name}.rrd", name)
            hooks = {"on_tick": rec.on_tick, "on_chunk": rec.on_chunk}
        ep = runner.run(task, seed + i, ablation, episode=i, **hooks)
        if rec is not None:
            rec.close()
        run.episodes.append(ep)
        if journal is not None:
            journal.append(runner.spec, task, ablation, ep)
        outcome = "succeeded" if ep.success else "failed"
        demo = f" demo {ep.demonstration}" if ep.demonstration is not None else ""
        print(
            f"[{runner.spec} {task} {ablation}] episode {i + 1}/{episodes} seed {ep.seed}{demo}: {outcome}, "
            f"metric {ep.metric:.2f}, peak force {ep.peak_force_n:.1f} N, {ep.sim_s:.1f} s sim in "
            f"{ep.wall_s:.1f} s ({ep.reason}{'; ' + ep.failure_mode if ep.failure_mode else ''})",
            file=progress,
            flush=True,
        )
    return run


def _cell(run: RunResult | None, figure: str = "metric_mean") -> str:
    if run is None or run.unsupported:
        return "n/a"
    value = getattr(run, figure)
    return f"{100 * value:.1f}%" if math.isfinite(value) else "-"


def format_run(run: RunResult) -> str:
    if run.unsupported:
        return f"{run.policy} on {run.task} ({run.ablation}): n/a: {run.unsupported}"
    lines = [
        f"policy {run.policy}, task {run.task}, ablation {run.ablation}: {run.n} episode(s)",
        f"{'ep':>3} {'seed':>5} {'outcome':<10} {'metric':>6} {'peak F':>8} {'sim s':>6}  reason",
    ]
    for e in run.episodes:
        outcome = "succeeded" if e.success else ("stopped" if e.safety_stop else "failed")
        lines.append(
            f"{e.episode:>3} {e.seed:>5} {outcome:<10} {e.metric:>6.2f} {e.peak_force_n:>6.1f} N {e.sim_s:>6.1f}  "
            f"{e.reason}"
        )
    metric = "erased fraction" if run.task == "erase" else "metric"
    modes = ", ".join(f"{m.replace('_', ' ')} {n}" for m, n in run.failure_modes.items())
    lines.append(
        f"success {100 * run.success_rate:.1f}% ({sum(e.success for e in run.episodes)}/{run.n}), "
        f"{metric} {run.metric_mean:.3f}, safety stops {run.safety_stops}; failures: {modes}"
    )
    return "\n".join(lines)


def _table(title: str, header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]

    def fmt(row: list[str]) -> str:
        cells = zip(row, widths, strict=True)
        return " | ".join(str(c).ljust(w) if i == 0 else str(c).rjust(w) for i, (c, w) in enumerate(cells))

    sep = "-+-".join("-" * w for w in widths)
    return "\n".join([title, fmt(header), sep, *(fmt(r) for r in rows)])


def format_tables(runs: dict[tuple[str, str, str], RunResult], policies: list[str], tasks: list[str]) -> str:
    parts = []
    rows = []
    for p in policies:
        row = [p] + [_cell(runs.get((p, t, "none"))) for t in tasks if t in CONTACT_RICH]
        vals = [runs.get((p, t, "none")) for t in CONTACT_RICH if t in tasks]
        ok = [r.metric_mean for r in vals if r is not None and not r.unsupported]
        row.append(f"{100 * float(np.mean(ok)):.1f}%" if ok and len(ok) == len(vals) else "n/a")
        row += [_cell(runs.get((p, t, "none"))) for t in tasks if t not in CONTACT_RICH]
        rows.append(row)
    header = (
        ["method"] + [t for t in tasks if t in CONTACT_RICH] + ["average"] + [t for t in tasks if t not in CONTACT_RICH]
    )
    parts.append(
        _table(
            "Table 1: success rate per task (erase: erased fraction); average over the contact-rich tasks", header, rows
        )
    )
    if "erase" in tasks:
        rows = [[p] + [_cell(runs.get((p, "erase", a))) for a in ERASE_ABLATIONS] for p in policies]
        parts.append(
            _table(
                "Table 2: erase, components of the compliance expert (erased fraction)",
                ["method"] + [ABLATION_TITLES[a] for a in ERASE_ABLATIONS],
                rows,
            )
        )
    if "pivot" in tasks:
        rows = [[p] + [_cell(runs.get((p, "pivot", a))) for a in PIVOT_ABLATIONS] for p in policies]
        parts.append(
            _table(
                "Table 3: pivot, variable vs fixed stiffness (success rate)",
                ["method", "variable K (none)"] + [ABLATION_TITLES[a] for a in PIVOT_ABLATIONS if a != "none"],
                rows,
            )
        )
    ran = [r for r in runs.values() if not r.unsupported and r.n]
    if ran:
        parts.append(
            _table(
                "Failure modes per run (episodes)",
                ["method", "task", "ablation", *(m.replace("_", " ") for m in FAILURE_MODES)],
                [[r.policy, r.task, r.ablation, *(str(v) for v in r.failure_modes.values())] for r in ran],
            )
        )
    notes = sorted({f"n/a {r.policy} on {r.task}: {r.unsupported}" for r in runs.values() if r.unsupported})
    if notes:
        parts.append("\n".join(notes))
    return "\n\n".join(parts)


def table_plan(tasks: list[str]) -> list[tuple[str, str]]:
    """(task, ablation) cells of --table: every task without ablation, then Table 2 and 3's."""
    cells = [(t, "none") for t in tasks]
    if "erase" in tasks:
        cells += [("erase", a) for a in ERASE_ABLATIONS if a != "none"]
    if "pivot" in tasks:
        cells += [("pivot", a) for a in PIVOT_ABLATIONS if a != "none"]
    return cells


# --- outputs ----------------------------------------------------------------------------------


def _slug(spec: str) -> str:
    kind, _, path = spec.partition(":")
    name = Path(path.rstrip("/")).name if path else ""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in (f"{kind}_{name}" if name else kind))


def write_outputs(out: Path, runs: list[RunResult], meta: dict[str, Any], progress=None) -> list[Path]:
    """results.json, profiles/*.csv and (with matplotlib) plots/*.png under `out`; returns the files."""
    progress = progress or sys.stderr
    out.mkdir(parents=True, exist_ok=True)
    written = []
    results = {**meta, "runs": [r.record() for r in runs], "profile_columns": PROFILE_COLUMNS}
    path = out / "results.json"
    path.write_text(json.dumps(results, indent=2) + "\n")
    written.append(path)
    prof = out / "profiles"
    for r in runs:
        for e in r.episodes:
            prof.mkdir(exist_ok=True)
            p = prof / f"{_slug(r.policy)}_{r.task}_{r.ablation}_ep{e.episode:03d}.csv"
            rows = [",".join(PROFILE_COLUMNS)] + [",".join(f"{v:.6g}" for v in row) for row in e.profile]
            p.write_text("\n".join(rows) + "\n")
            written.append(p)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(
            "compvla eval: matplotlib is not installed: no plots written (pip install matplotlib, "
            "or the compvla[dev] extra); results.json and profiles/ are complete",
            file=progress,
        )
        return written
    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    written.append(_plot_success(plt, plots / "success.png", runs))
    for r in runs:
        if r.episodes:
            written.append(_plot_profile(plt, plots / f"profile_{_slug(r.policy)}_{r.task}_{r.ablation}_ep000.png", r))
    return written


def _plot_success(plt, path: Path, runs: list[RunResult]) -> Path:
    ran = [r for r in runs if not r.unsupported and r.n]
    groups = list(dict.fromkeys((r.task, r.ablation) for r in ran))
    policies = list(dict.fromkeys(r.policy for r in ran))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(groups) + 1.5), 3.6))
    width = 0.8 / max(1, len(policies))
    for j, p in enumerate(policies):
        xs, ys = [], []
        for i, (t, a) in enumerate(groups):
            r = next((r for r in ran if (r.policy, r.task, r.ablation) == (p, t, a)), None)
            if r is not None:
                xs.append(i + (j - (len(policies) - 1) / 2) * width)
                ys.append(100 * r.metric_mean)
        bars = ax.bar(xs, ys, width=width, label=p)
        ax.bar_label(bars, fmt="%.0f", fontsize=7)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels([t if a == "none" else f"{t}\n{a}" for t, a in groups])
    ax.set_ylabel("success % (erase: erased fraction)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8)
    ax.set_title("success per method and task")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _plot_profile(plt, path: Path, run: RunResult) -> Path:
    e = run.episodes[0]
    a = np.array(e.profile, dtype=float).reshape(-1, len(PROFILE_COLUMNS))
    col = {c: i for i, c in enumerate(PROFILE_COLUMNS)}
    t = a[:, col["t_s"]]
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for c in ("fx", "fy", "fz", "f_norm"):
        axes[0].plot(t, a[:, col[c]], label=c)
    axes[0].set_ylabel("TCP force [N]")
    for c in ("kp_1", "kp_2", "kp_3"):
        axes[1].plot(t, a[:, col[c]], label=c + " [N/m]" + (" (along d)" if c == "kp_1" else ""))
    ax_r = axes[1].twinx()
    for c in ("kR_1", "kR_2", "kR_3"):
        ax_r.plot(t, a[:, col[c]], ":", label=c + " [Nm/rad]")
    axes[1].set_ylabel("stiffness k_p [N/m]")
    ax_r.set_ylabel("k_R [Nm/rad] (dotted)")
    ax_r.legend(fontsize=7, loc="upper right")
    for c in ("d_x", "d_y", "d_z"):
        axes[2].plot(t, 100 * a[:, col[c]], label=c + " [cm]")
    axes[2].set_ylabel("displacement d_p [cm]")
    axes[2].set_xlabel("sim time [s]")
    for ax in axes:
        ax.legend(fontsize=7, loc="upper left")
        ax.grid(alpha=0.3)
    outcome = "succeeded" if e.success else f"failed: {e.reason}"
    fig.suptitle(f"{run.policy} {run.task} ({run.ablation}), episode 0 seed {e.seed}: {outcome}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


# --- the command ------------------------------------------------------------------------------


def add_arguments(ev) -> None:
    from services.policy.ablations import ABLATIONS

    ev.add_argument("--task", default=None, help="sim task (erase, pivot, cup_dispense, pick_place)")
    ev.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="SPEC",
        help="scripted (default), replay:DATASET_DIR, compvla:CHECKPOINT_DIR or pi0:CHECKPOINT_DIR "
        "(repeat it with --table)",
    )
    ev.add_argument("--episodes", type=int, default=10, metavar="N", help="episodes per task and method (default 10)")
    ev.add_argument("--seed", type=int, default=0, metavar="S", help="episode i runs scene seed S + i (default 0)")
    ev.add_argument("--ablation", choices=ABLATIONS, default="none", help="serve-time ablation (paper Sec. 5.3)")
    ev.add_argument(
        "--anchor",
        choices=ANCHOR_MODES,
        default="measured",
        help="where a learned model's chunks start: the measured TCP pose (the paper's, default), the "
        "previous chunk's reference carried on, or carried in free space and measured in contact",
    )
    ev.add_argument(
        "--perturb",
        action="store_true",
        help="displace every episode's scene within its task's declared uncertainty (Task.uncertain: "
        "erase's board height and tilt, ...); a replay keeps its demonstration",
    )
    ev.add_argument(
        "--shift",
        action="append",
        default=None,
        metavar="NAME=DELTA",
        help="displace the task's declared parameter NAME by DELTA (SI units, rad) from every episode's "
        "seed (a replay's: its demonstration's), e.g. box_half_x=-0.02; repeatable; a sweep's --perturb",
    )
    ev.add_argument(
        "--period",
        type=float,
        default=CHUNK_DT_S,  # a chunk every chunk step, as compvla-policy serve
        metavar="S",
        help="start an inference every S s of sim time (default 0.1, a chunk step; as compvla-policy serve "
        "--period): between two the controller goes on along the last chunk",
    )
    ev.add_argument("--table", action="store_true", help="run the paper's Table 1 grid and its two ablations")
    ev.add_argument(
        "--out", metavar="DIR", default=None,
        help="write results.json, profiles/ and plots/ here; episodes.jsonl there resumes an interrupted run",
    )  # fmt: skip
    ev.add_argument("--json", action="store_true", help="print one JSON object of the figures as the last line")
    ev.add_argument(
        "--rrd",
        metavar="DIR",
        default=None,
        help="write an .rrd per episode here (what `compvla view` shows: TCP path, chunks, virtual target, "
        "stiffness ellipsoid, wrench, k/d/force plots; open with `rerun FILE`; needs the viewer extra)",
    )
    ev.add_argument(
        "--max-seconds",
        type=float,
        default=None,
        metavar="S",
        help="end an episode after S s of sim time (default: the task's own time limit)",
    )
    ev.add_argument("--device", default=None, help="torch device for model policies (default: cuda when present)")


def parse_shift(items: list[str] | None, task: str | None, *, table: bool) -> dict[str, float]:
    """`--shift NAME=DELTA ...` -> {name: delta}, each NAME one of `task`'s declared parameters."""
    from services.sim.tasks import task_class

    if not items:
        return {}
    if table or not task:
        raise EvalError("--shift names one task's parameters: give it with --task, not --table")
    declared = task_class(task).randomisation
    shift: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise EvalError(f"--shift {item!r}: give NAME=DELTA, e.g. box_half_x=-0.02")
        if name not in declared:
            raise EvalError(f"--shift {item!r}: {task} has no parameter {name!r}; it has {', '.join(declared)}")
        if name in shift:
            raise EvalError(f"--shift {item!r}: {name} is shifted twice")
        try:
            delta = float(value)
        except ValueError:
            raise EvalError(f"--shift {item!r}: DELTA {value!r} is not a number") from None
        if not math.isfinite(delta):
            raise EvalError(f"--shift {item!r}: DELTA must be finite")
        shift[name] = delta
    return shift


def run_eval(args, out=None, progress=None) -> int:
    """`compvla eval` with parsed `args`; tables to `out` (stdout), progress to `progress` (stderr)."""
    from services.sim.tasks import TASKS
    from services.sim.tasks.base import SceneShiftError

    out, progress = out or sys.stdout, progress or sys.stderr

    try:
        policies = args.policy or ["scripted"]
        if args.episodes < 1:
            raise EvalError(f"--episodes must be at least 1, got {args.episodes}")
        if args.max_seconds is not None and not args.max_seconds > 0:
            raise EvalError(f"--max-seconds must be positive, got {args.max_seconds}")
        period_s = getattr(args, "period", CHUNK_DT_S)
        period_ticks(period_s)  # refused before any checkpoint loads (EpisodeRunner keeps the ticks)
        if args.table:
            if args.ablation != "none":
                raise EvalError("--table runs its own ablations (Tables 2 and 3): leave out --ablation")
            tasks = [args.task] if args.task else list(TASKS)
        else:
            if not args.task:
                raise EvalError("give --task TASK (or --table for the whole grid)")
            if len(policies) != 1:
                raise EvalError("give one --policy for a single run (several only with --table)")
            tasks = [args.task]
        for t in tasks:
            if t not in TASKS:
                raise EvalError(f"unknown task {t!r}; valid tasks: {', '.join(TASKS)}")
        shift = parse_shift(getattr(args, "shift", None), args.task, table=args.table)
        if shift and getattr(args, "perturb", False):
            raise EvalError("--shift and --perturb are exclusive: a scene is shifted or re-drawn, not both")
        journal = None
        anchor = getattr(args, "anchor", "measured")
        if args.out:
            settings = {"perturb": bool(getattr(args, "perturb", False)), "max_seconds": args.max_seconds}
            if anchor != "measured":  # journals of the default stay as they were
                settings["anchor"] = anchor
            if shift:
                settings["shift"] = shift
            if period_s != CHUNK_DT_S:
                settings["period"] = period_s
            journal = EpisodeJournal(Path(args.out), settings, progress=progress)
        runners = {}
        for spec in policies:
            backend = load_policy(spec, args.device, anchor)
            backend.warmup()
            if not args.table:
                reason = backend.check_task(args.task)
                if reason:
                    raise EvalError(f"policy {spec} cannot run task {args.task!r}: {reason}")
            runners[spec] = EpisodeRunner(
                backend,
                spec,
                max_seconds=args.max_seconds,
                perturb=bool(getattr(args, "perturb", False)),
                shift=shift,
                period_s=period_s,
            )
    except EvalError as exc:
        print(f"compvla eval: {exc}", file=progress)
        return 2
    cells = table_plan(tasks) if args.table else [(args.task, args.ablation)]
    t0 = time.perf_counter()
    runs: dict[tuple[str, str, str], RunResult] = {}
    try:
        for spec, runner in runners.items():
            for task, ablation in cells:
                runs[(spec, task, ablation)] = run_policy(
                    runner, task, ablation, args.episodes, args.seed, progress=progress,
                    rrd=getattr(args, "rrd", None), journal=journal,
                )  # fmt: skip
    except SceneShiftError as exc:  # found at the first seed whose scene it cannot shift
        print(f"compvla eval: --shift: {exc} (the episodes before it are kept in --out's journal)", file=progress)
        return 2
    ordered = list(runs.values())
    if args.table:
        print(format_tables(runs, policies, tasks), file=out)
    else:
        print(format_run(ordered[0]), file=out)
    if args.out:
        meta = {
            "command": getattr(args, "argv", None),
            "episodes": args.episodes,
            "seed": args.seed,
            "max_seconds": args.max_seconds,
            "perturb": bool(getattr(args, "perturb", False)),
            **({"shift": shift} if shift else {}),
            "period_s": period_s,
            "wall_s": round(time.perf_counter() - t0, 2),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        files = write_outputs(Path(args.out), ordered, meta, progress=progress)
        print(f"wrote {len(files)} file(s) under {args.out}", file=progress)
    if args.json:
        if args.table:
            print(json.dumps({"table": [r.summary() for r in ordered]}), file=out)
        else:
            print(json.dumps(ordered[0].summary()), file=out)
    return 0
