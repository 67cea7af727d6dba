"""`compvla eval`: the in-process lockstep evaluation, its JSON figures, outputs
and errors; the replay policy on recorded demonstrations; the ablation `position` against the
demonstrations' own compliance on erase."""

from __future__ import annotations

import csv
import json
import subprocess
import threading

import numpy as np
import pytest
from compvla_test_support import script, stream_states, wait_until

from services.cli.main import main
from services.policy.ablations import POSITION_K
from services.policy.replay import load_demonstrations
from services.policy.scripted import SCRIPTS
from shared.dataset import DT
from shared.messages import CHUNK_HORIZON, MotionChunk, RobotState
from shared.pubsub import MessagePublisher, subscribe
from shared.session import session_scope, settings_from_env

FIGURES = {"task", "policy", "ablation", "episodes", "success_rate", "metric_mean", "safety_stops", "failure_modes"}


def run_json(capsys, *args: str) -> tuple[int, dict, str]:
    rc = main(["eval", *args, "--json"])
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    return rc, json.loads(lines[-1]) if rc == 0 else {}, captured.out + captured.err


@pytest.fixture(scope="module")
def demos(erase_demos):
    """Two recorded erase demonstrations (seeds 3 and 4), converted: the session's (conftest.py)."""
    return erase_demos[1]


@pytest.mark.parametrize("task", sorted(SCRIPTS))
def test_scripted_policy_succeeds_on_most_seeds(task, capsys):
    rc, fig, text = run_json(capsys, "--task", task, "--policy", "scripted", "--episodes", "3", "--seed", "0")
    assert rc == 0, text
    assert set(fig) == FIGURES, fig
    assert fig["task"] == task and fig["policy"] == "scripted" and fig["ablation"] == "none"
    assert fig["episodes"] == 3
    assert fig["success_rate"] >= 2 / 3, text
    assert fig["safety_stops"] == 0, text
    if task != "erase":
        assert fig["metric_mean"] == fig["success_rate"]
    assert "success" in text and "episode 3/3 seed 2" in text  # the table and the per-episode progress


def test_replay_reproduces_the_demonstrations_and_position_control_does_markedly_worse(demos, tmp_path, capsys):
    figs, results = {}, {}
    for ablation in ("none", "position"):
        out = tmp_path / ablation
        # --seed is overridden by the demonstrations' own scene seeds (3 and 4)
        args = ["--task", "erase", "--policy", f"replay:{demos}", "--episodes", "2", "--seed", "100"]
        rc, figs[ablation], text = run_json(capsys, *args, "--ablation", ablation, "--out", str(out))
        assert rc == 0, text
        assert set(figs[ablation]) == FIGURES and figs[ablation]["ablation"] == ablation
        results[ablation] = json.loads((out / "results.json").read_text())
    none, position = figs["none"], figs["position"]
    print("replay erase none:", none, "position:", position)
    assert none["metric_mean"] >= 0.8 and none["success_rate"] == 1.0, results["none"]
    assert position["metric_mean"] <= none["metric_mean"] and position["success_rate"] <= none["success_rate"]
    # What erasing needs and stiff position control cannot give: the demonstrated pressing force.
    # Both runs replay the same demonstrations on the same clock, so their 10 Hz rows align.
    for ep in range(2):
        f = {}
        for ablation in ("none", "position"):
            with open(tmp_path / ablation / "profiles" / f"replay_{demos.name}_erase_{ablation}_ep{ep:03d}.csv") as fh:
                f[ablation] = np.array([float(r["fz"]) for r in csv.DictReader(fh)])
        n = min(len(f["none"]), len(f["position"]))
        wiping = f["none"][:n] > 2.0  # the none replay presses there, as the demonstration did
        # at least 1 s of pressing; recorded demonstrations vary (operator and controller meet over
        # zenoh), and the two seeds' replays pressed for 1.5 to 2.8 s over repeated recordings
        assert wiping.sum() >= 10, wiping.sum()
        pressed, position_force = np.median(f["none"][:n][wiping]), np.median(f["position"][:n][wiping])
        assert 4.0 < pressed < 25.0, pressed  # the demonstrations pressed with 6-10 N
        assert position_force < 0.25 * pressed, (position_force, pressed)

    (run,) = results["position"]["runs"]
    episodes = run["per_episode"]
    assert [e["seed"] for e in episodes] == [3, 4] and [e["demonstration"] for e in episodes] == [0, 1]
    # Stiff tracking stays stable: no controller fault, no safety stop, no torque step above the FCI's 1 Nm/ms.
    assert not any(e["reason"].startswith("controller fault") for e in episodes), episodes
    assert run["safety_stops"] == 0 and run["max_torque_step_nm"] <= 1.0 + 1e-9

    # 10 Hz profiles: the position run tracked k at the FR3 limits with d = 0 once the filter settled.
    with open(tmp_path / "position" / "profiles" / f"replay_{demos.name}_erase_position_ep000.csv") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["t_s"]) for r in rows])
    assert np.allclose(np.diff(t), DT, atol=2e-3) and len(rows) >= 40
    late = rows[5:]
    assert all(float(r["kp_1"]) == pytest.approx(POSITION_K[3]) for r in late)
    assert all(float(r["d_z"]) == 0.0 for r in late)
    with open(tmp_path / "none" / "profiles" / f"replay_{demos.name}_erase_none_ep000.csv") as f:
        rows = list(csv.DictReader(f))
    assert max(float(r["d_z"]) for r in rows) > 0.005  # the demonstrations' labels press into the board
    assert min(float(r["kp_1"]) for r in rows) < 450.0  # and soften along the contact (axis 1 along d)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return
    plots = tmp_path / "position" / "plots"
    assert (plots / "success.png").stat().st_size > 1000
    assert (plots / f"profile_replay_{demos.name}_erase_position_ep000.png").stat().st_size > 1000


def test_replay_backend_chunks_follow_the_demonstration(demos):
    from services.policy.replay import ReplayBackend
    from shared import se3
    from shared.episode import Observation

    backend = ReplayBackend(demos)
    assert [d.seed for d in backend.demos] == [3, 4] and {d.task for d in backend.demos} == {"erase"}
    assert "no demonstration of task 'pivot'" in backend.check_task("pivot")
    assert backend.check_task("erase") is None
    demo = backend.select(3, "erase")  # the 4th evaluation episode replays demonstration 3 mod 2
    assert demo.index == 1 and demo.seed == 4
    backend.start_episode("erase", "", demo)

    def obs(t_s: float) -> Observation:
        state = RobotState(
            stamp_ns=10**12 + int(round(t_s * 1e9)),
            q=np.zeros(7),
            dq=np.zeros(7),
            tau_measured=np.zeros(7),
            tcp_pose=[0.5, 0, 0.2, 1, 0, 0, 0],  # ignored: the reference is the demonstration's
            tcp_twist=np.zeros(6),
            wrench_tcp=np.zeros(6),
            gripper_width=0.04,
            mode="test",
        )
        return Observation(state, {}, "", "erase", 0.0)

    first = backend.infer(obs(0.0))
    np.testing.assert_allclose(first.start, demo.poses[0], atol=1e-9)
    later = backend.infer(obs(2.0))  # frame 20; step i of the chunk belongs to frame 21 + i
    np.testing.assert_allclose(later.start, demo.poses[20], atol=1e-9)
    assert later.twists.shape == (CHUNK_HORIZON, 6) and later.stiffness.shape == (CHUNK_HORIZON, 6)
    np.testing.assert_allclose(later.stiffness[0], demo.stiffness[21], atol=1e-6)
    np.testing.assert_allclose(later.displacement[4], demo.displacement[25], atol=1e-6)
    poses = se3.integrate_body_twists(later.start, later.twists, later.dt)
    np.testing.assert_allclose(poses[9], demo.poses[30], atol=1e-6)
    assert not backend.exhausted(10**12 + int(demo.duration_s * 1e9))
    assert backend.exhausted(10**12 + int((demo.duration_s + 1.5) * 1e9))
    end = backend.infer(obs(demo.duration_s + 5.0))  # past the end: hold the last pose
    np.testing.assert_allclose(end.twists, 0.0, atol=1e-9)


def test_table_runs_the_grid_and_both_ablations(capsys):
    rc = main(["eval", "--table", "--policy", "scripted", "--episodes", "1", "--max-seconds", "8", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.out + captured.err
    out = captured.out
    titles = ("Table 1", "Table 2: erase", "Table 3: pivot", "position control (position)", "fixed K (fixed_k)")
    for title in (*titles, "(fixed_k_force)"):
        assert title in out, out
    table = json.loads(out.strip().splitlines()[-1])["table"]
    cells = {(c["task"], c["ablation"]): c for c in table}
    ablated = {("erase", "no_virtual"), ("erase", "position"), ("pivot", "fixed_k"), ("pivot", "fixed_k_force")}
    assert set(cells) >= {("erase", "none"), *ablated}
    assert all(set(c) == FIGURES for c in table)
    assert cells[("erase", "none")]["metric_mean"] == 1.0
    assert cells[("erase", "position")]["metric_mean"] < 1.0  # the script's plan with no press erases nothing
    for task in {"pivot", "cup_dispense", "pick_place"} - set(SCRIPTS):
        assert cells[(task, "none")]["episodes"] == 0  # n/a: no scripted policy yet
        assert f"n/a scripted on {task}: no scripted policy" in out


def test_the_ablation_cells_are_na_for_a_policy_that_predicts_no_compliance(capsys):
    """Tables 2 and 3 ablate CompVLA's k and d: pi0's chunks carry stiff gains, nothing to ablate."""
    from types import SimpleNamespace

    from services.cli.eval import run_policy
    from services.policy.model_backend import Pi0Backend

    assert Pi0Backend.predicts_compliance is False
    runner = SimpleNamespace(
        spec="pi0:ckpt", backend=SimpleNamespace(predicts_compliance=False, check_task=lambda t: None)
    )
    run = run_policy(runner, "erase", "no_virtual", 3, 0)  # the runner's run() would fail: never called
    assert run.n == 0 and "predicts no compliance" in run.unsupported
    assert "n/a" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args, message",
    [
        (["--task", "bogus"], "unknown task 'bogus'; valid tasks: erase, pivot, cup_dispense, pick_place"),
        (["--task", "erase", "--policy", "magic"], "unknown policy spec 'magic'"),
        (["--task", "erase", "--policy", "replay:/no/such/dataset"], "no such dataset directory '/no/such/dataset'"),
        (["--task", "erase", "--policy", "compvla:/no/such/ckpt"], "no such checkpoint directory '/no/such/ckpt'"),
        (["--task", "erase", "--policy", "scripted", "--policy", "scripted"], "give one --policy"),
        (["--policy", "scripted"], "give --task TASK (or --table"),
        (["--task", "erase", "--episodes", "0"], "--episodes must be at least 1"),
        (["--task", "pivot", "--shift", "box_half_x"], "give NAME=DELTA"),
        (["--task", "pivot", "--shift", "height=0.01"], "pivot has no parameter 'height'; it has lip_x, plate"),
        (["--task", "pivot", "--shift", "box_half_x=-1cm"], "DELTA '-1cm' is not a number"),
        (["--task", "pivot", "--shift", "plate=0.01", "--shift", "plate=0.02"], "plate is shifted twice"),
        (["--table", "--shift", "plate=0.01"], "give it with --task, not --table"),
        (["--task", "pivot", "--shift", "plate=0.01", "--perturb"], "--shift and --perturb are exclusive"),
        (["--task", "erase", "--shift", "height=0.5"], "erase height: "),  # the first episode's scene refuses it
        (["--task", "erase", "--period", "0"], "--period must be a positive whole number of 1 ms ticks, got 0.0"),
        (["--task", "erase", "--period", "0.0005"], "--period must be a positive whole number of 1 ms ticks"),
        (["--task", "erase", "--period", "nan"], "--period must be a positive whole number of 1 ms ticks"),
        (["--task", "erase", "--period", "150"], "--period 150.0 s is longer than the longest chunk (100 s)"),
    ],
)
def test_clear_errors(args, message, capsys):
    assert main(["eval", *args]) == 2
    err = capsys.readouterr().err
    assert message in err, err


def test_clear_errors_for_datasets_and_tasks_a_policy_cannot_run(tmp_path, demos, capsys):
    assert main(["eval", "--task", "erase", "--policy", f"replay:{tmp_path}"]) == 2
    assert "no meta/info.json: not a LeRobot dataset" in capsys.readouterr().err
    assert main(["eval", "--task", "pivot", "--policy", f"replay:{demos}"]) == 2
    assert "has no demonstration of task 'pivot'" in capsys.readouterr().err
    unscripted = [t for t in ("pivot", "cup_dispense", "pick_place") if t not in SCRIPTS]
    if unscripted:
        assert main(["eval", "--task", unscripted[0], "--policy", "scripted"]) == 2
        assert f"no scripted policy for task '{unscripted[0]}'" in capsys.readouterr().err


def test_console_script_reports_errors():
    r = subprocess.run([script("compvla"), "eval", "--task", "nope"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "compvla eval: unknown task 'nope'" in r.stderr, r.stderr


def test_served_replay_publishes_the_demonstration(procs, demos):
    """`compvla-policy serve --policy replay:DIR --task erase`: chunks from the first demonstration."""
    settings = settings_from_env()
    service = procs.start(script("compvla-policy"), "serve", "--policy", f"replay:{demos}", "--task", "erase")
    received: list[MotionChunk] = []
    stop = threading.Event()
    with session_scope(settings) as session:
        sub = subscribe(session, settings.keys.policy_chunk, MotionChunk, lambda m, _: received.append(m))
        pub = MessagePublisher(session, settings.keys.robot_state, first_put_wait_s=0)

        thread = stream_states(pub, stop, [0.5, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0])
        try:
            ok = wait_until(lambda: len(received) >= 2 or service.poll() is not None, timeout=30)
            assert ok and received, service.stderr.read() if service.poll() is not None else "no chunks"
        finally:
            stop.set()
            thread.join(2)
            sub.undeclare()
            pub.close()
    first = load_demonstrations(demos)[0]
    c = received[0]
    assert c.policy == f"replay:{demos.name}/0" and c.T == 25
    np.testing.assert_allclose(c.start_pose[:3], first.poses[0][:3, 3], atol=1e-3)  # the demonstration's, not ours
    assert service.poll() is None, service.stderr.read()


def test_perturb_displaces_the_scene_and_replays_the_same_demonstration(demos):
    """`--perturb`: the demonstration's scene with its uncertain parameters re-drawn (board height
    and tilt), the arm's start and the replayed chunks unchanged; failure modes counted."""
    from services.cli.eval import FAILURE_MODES, EpisodeRunner, RunResult
    from services.policy.replay import ReplayBackend

    class Recording(ReplayBackend):
        def start_episode(self, task, instruction, selected=None, seed=None):
            super().start_episode(task, instruction, selected, seed)
            self.made, self.first_ns = [], None

        def infer(self, obs):
            if self.first_ns is None:
                self.first_ns = obs.state.stamp_ns
            out = super().infer(obs)
            self.made.append((obs.state.stamp_ns - self.first_ns, out))
            return out

    results, made, starts = {}, {}, {}
    for perturb in (False, True):
        backend = Recording(demos)
        runner = EpisodeRunner(backend, f"replay:{demos}", max_seconds=3.0, perturb=perturb)

        def first_state(env, loop, out, key=perturb):
            starts.setdefault(key, (env.robot.tcp_pose().copy(), dict(env.task.params)))

        results[perturb] = runner.run("erase", 0, "position", episode=0, on_tick=first_state)
        made[perturb] = backend.made
    plain, moved = results[False], results[True]
    assert plain.perturbation == {} and set(moved.perturbation) == {"height", "pitch", "roll"}
    for name, (was, now) in moved.perturbation.items():
        assert starts[False][1][name] == pytest.approx(was, abs=1e-6) and was != now
        assert starts[True][1][name] == pytest.approx(now, abs=1e-6)
    np.testing.assert_allclose(starts[True][0], starts[False][0], atol=1e-3)  # the arm starts alike
    # The demonstration is unchanged: the same chunks at the same times since the start.
    assert len(made[True]) == len(made[False]) >= 20
    for (t_a, a), (t_b, b) in zip(made[False], made[True], strict=True):
        assert t_a == t_b
        for key in ("start", "twists", "stiffness", "displacement", "gripper"):
            np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=1e-9)
    run = RunResult("erase", "replay", "position", [plain, moved])
    modes = run.failure_modes
    assert list(modes) == list(FAILURE_MODES) and sum(modes.values()) == sum(not e.success for e in run.episodes)


def test_pivot_a_fixed_stiffness_slips_the_fixture_where_the_demonstrated_compliance_pivots(tmp_path):
    """Table 3's regime: a demonstration replayed where the box is 1.0 cm longer and the fixture
    2 mm farther (the pivot's declared uncertainty, seed 2001's draw 1) pivots with its own k and
    d (200 N/m along the face normal absorbs the offset) and slips the fixture's clamp with the
    fixed K of (30 Nm/rad, 500 N/m), the predicted d kept."""
    from demos_support import convert_demos, record_demos

    from services.cli.eval import EpisodeRunner, failure_mode
    from services.policy.replay import ReplayBackend
    from services.sim.tasks.pivot import FIXTURE_HOLD_N

    ds = convert_demos(record_demos(tmp_path / "mcap", task="pivot", seeds=(2001,), cameras=()), tmp_path / "ds")
    runner = EpisodeRunner(ReplayBackend(ds), f"replay:{ds}", perturb=True)
    peaks, results = {}, {}
    for ablation in ("none", "fixed_k"):

        def on_tick(env, loop, out, key=ablation):
            peaks[key] = env.task.fixture_peak

        results[ablation] = runner.run("pivot", 0, ablation, episode=1, on_tick=on_tick)
    own, fixed = results["none"], results["fixed_k"]
    was, now = own.perturbation["box_half_x"]
    assert own.perturbation == fixed.perturbation and now > was
    assert own.success, own.reason
    assert peaks["none"] < FIXTURE_HOLD_N - 3.0
    assert not fixed.success and fixed.reason == "pressed too hard: the fixture's clamp slipped"
    assert failure_mode(fixed.reason, fixed.safety_stop, fixed.contact_kept) == "safety_stop"


def test_pivot_a_fixed_stiffness_with_the_force_kept_loses_a_face_the_demonstrated_compliance_follows(tmp_path):
    """The drift failure: where the pushed face stands 4 cm farther along its normal than the
    demonstrated arc (the box 4 cm shorter, `--shift box_half_x=-0.02`), the demonstration's own
    k and d (200 N/m along the normal over 8-9 cm of d) follow it and pivot the box; the fixed K of
    (30 Nm/rad, 500 N/m) with the force kept (d shortened to 3-3.6 cm) loses the contact."""
    from demos_support import convert_demos, record_demos

    from services.cli.eval import EpisodeRunner
    from services.policy.replay import ReplayBackend

    ds = convert_demos(record_demos(tmp_path / "mcap", task="pivot", seeds=(2002,), cameras=()), tmp_path / "ds")
    runner = EpisodeRunner(ReplayBackend(ds), f"replay:{ds}", shift={"box_half_x": -0.02})
    own = runner.run("pivot", 0, "none")
    fixed = runner.run("pivot", 0, "fixed_k_force")
    was, now = own.perturbation["box_half_x"]
    assert now == pytest.approx(was - 0.02) and fixed.perturbation == own.perturbation
    assert own.success, own.reason
    assert not fixed.success and fixed.failure_mode == "lost_contact", (fixed.reason, fixed.contact_kept)


@pytest.mark.parametrize(
    "reason, stop, kept, mode",
    [
        ("safety_stop: tcp force 61.0 N > 60 N", True, 1.0, "safety_stop"),
        ("pressed too hard", False, None, "safety_stop"),  # the task's own limit (cup dispense)
        ("pressed too hard: the fixture's clamp slipped", False, 1.0, "safety_stop"),  # pivot
        ("replay ended: the demonstration is over", False, 0.1, "lost_contact"),
        ("timeout", False, 0.2, "lost_contact"),
        ("timeout", False, 0.9, "timeout"),
        ("replay ended: the demonstration is over", False, None, "timeout"),
        ("box slipped off the fixture", False, 0.8, "other"),
    ],
)
def test_failure_modes_are_told_apart(reason, stop, kept, mode):
    from services.cli.eval import failure_mode

    assert failure_mode(reason, stop, kept) == mode


def test_a_model_sees_frames_of_the_size_it_was_trained_on(demos):
    """A backend that declares `camera_size` (a model: its dataset's image size) gets frames
    rendered at that size, as the recorder rendered its training images, not resized ones."""
    from services.cli.eval import EpisodeRunner
    from services.policy.replay import ReplayBackend

    class Sized(ReplayBackend):
        cameras = ("front", "wrist")
        camera_size = (64, 48)
        shapes: set = set()

        def infer(self, obs):
            self.shapes.update(img.shape for img in obs.images.values())
            return super().infer(obs)

    backend = Sized(demos)
    EpisodeRunner(backend, f"replay:{demos}", max_seconds=0.5).run("erase", 0)
    assert backend.shapes == {(48, 64, 3)}


def test_period_starts_an_inference_every_period_of_sim_time():
    """`--period 0.3`: the policy is asked at sim times 0, 0.3, 0.6, 0.9 s of a 1 s episode, and the
    controller goes on along each chunk between two."""
    from services.cli.eval import EpisodeRunner
    from services.policy.scripted import ScriptedBackend

    asked: list[int] = []

    class Asked(ScriptedBackend):
        def infer(self, obs):
            asked.append(obs.state.stamp_ns)
            return super().infer(obs)

    backend = Asked()
    result = EpisodeRunner(backend, "scripted", max_seconds=1.0, period_s=0.3).run("erase", 0)
    assert np.allclose(np.diff(asked), 300_000_000) and len(asked) == 4, asked
    every_step = Asked()
    asked.clear()
    EpisodeRunner(every_step, "scripted", max_seconds=1.0).run("erase", 0)
    assert len(asked) == 10 and result.reason.startswith("timeout"), (len(asked), result.reason)


def test_an_interrupted_run_resumes_from_its_journal(tmp_path, capsys):
    """--out keeps each finished episode in episodes.jsonl: a second run into the same directory
    takes them instead of running them again, drops a line a crash cut off (that episode runs
    again), and refuses a journal recorded with other options."""
    out = tmp_path / "out"
    args = ["--task", "erase", "--policy", "scripted", "--seed", "0", "--max-seconds", "3", "--out", str(out)]
    rc, first, text = run_json(capsys, *args, "--episodes", "2")
    assert rc == 0, text
    journal = out / "episodes.jsonl"
    lines = journal.read_text().splitlines()
    assert len(lines) == 2 and [json.loads(x)["episode"]["seed"] for x in lines] == [0, 1]
    journal.write_text(lines[0] + "\n" + lines[1][: len(lines[1]) // 2])  # the second line cut off mid-write
    rc, again, text = run_json(capsys, *args, "--episodes", "3")
    assert rc == 0, text
    assert "dropping its cut-off last line" in text
    assert "episode 1/3 seed 0: recorded in" in text  # taken from the journal...
    assert "episode 2/3 seed 1: recorded in" not in text and "episode 3/3 seed 2: " in text  # ...the rest run
    assert again["episodes"] == 3
    kept = json.loads(lines[0])["episode"]
    episodes = json.loads((out / "results.json").read_text())["runs"][0]["per_episode"]
    assert episodes[0] == {k: v for k, v in kept.items() if k != "profile"}  # the recorded episode, unchanged
    assert len(journal.read_text().splitlines()) == 3
    assert (out / "profiles" / "scripted_erase_none_ep000.csv").is_file()  # its profile came back too
    rc, _, text = run_json(capsys, *args, "--episodes", "3", "--perturb")
    assert rc == 2 and "give another --out, or the same options to resume it" in text


def test_cells_run_apart_join_into_one_table_by_their_journals(tmp_path, capsys):
    """Cells run side by side into directories of their own; their journals concatenated make the
    table's journal, from which --table takes every episode (nothing runs again)."""
    common = ["--policy", "scripted", "--seed", "0", "--episodes", "1", "--max-seconds", "3"]
    cells = ("none", "no_virtual", "position")
    ran = {}
    for ablation in cells:
        rc, result, text = run_json(
            capsys, "--task", "erase", "--ablation", ablation, *common, "--out", str(tmp_path / ablation)
        )
        assert rc == 0, text
        ran[ablation] = result["metric_mean"]
    table = tmp_path / "table"
    table.mkdir()
    (table / "episodes.jsonl").write_text("".join((tmp_path / a / "episodes.jsonl").read_text() for a in cells))
    rc, result, text = run_json(capsys, "--table", "--task", "erase", *common, "--out", str(table))
    assert rc == 0, text
    assert text.count(": recorded in ") == 3 and " s sim in " not in text  # taken, not run
    assert {r["ablation"]: r["metric_mean"] for r in result["table"]} == ran
    runs = json.loads((table / "results.json").read_text())["runs"]
    assert sorted(r["ablation"] for r in runs) == sorted(cells)
    assert len((table / "episodes.jsonl").read_text().splitlines()) == 3  # nothing appended
