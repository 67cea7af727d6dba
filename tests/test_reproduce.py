"""`scripts/reproduce.py` (make reproduce): its stages refuse bad input with a clear message, say
what they would run, skip what is done and run the real recorder and converter end to end."""

import json
import subprocess
import sys

import pytest
from compvla_test_support import ROOT

SCRIPT = str(ROOT / "scripts" / "reproduce.py")


def reproduce(*args, timeout=840):
    return subprocess.run([sys.executable, SCRIPT, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--tasks", "erase,sweep"], "--tasks: unknown task(s) ['sweep']"),
        (["--stages", "demos,fly"], "--stages: unknown stage(s) ['fly']"),
        (["--redo", "nope"], "--redo: unknown stage(s) ['nope']"),
        (["--demos", "0"], "--demos must be >= 1"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--steps", "-5"], "--steps must be >= 1"),
        (["--candidates", "0"], "--candidates must be >= 1"),
        (["--select-episodes", "0"], "--select-episodes must be >= 1"),
        (["--episodes", "501"], "validation seeds 500-504 overlap the evaluation's seeds 0-500"),
        (["--select-episodes", "600"], "overlap the demonstrations' seeds 1000-1099"),
        (["--train-seeds", "1000,x"], "--train-seeds '1000,x': 'x' is not a seed"),
        (["--train-seeds", "2,-1"], "'-1' is not a seed"),
        (["--train-seeds", "2,3,2"], "seed 2 is given twice"),
    ],
)
def test_bad_input_is_refused_naming_it(tmp_path, args, message):
    r = reproduce("--work", str(tmp_path / "w"), *args)
    assert r.returncode == 2 and message in r.stderr, r.stderr
    assert not (tmp_path / "w").exists()


def test_a_work_path_that_is_a_file_is_refused(tmp_path):
    (tmp_path / "w").write_text("x")
    r = reproduce("--work", str(tmp_path / "w"))
    assert r.returncode == 2 and "exists and is not a directory" in r.stderr, r.stderr


def test_each_stage_needs_the_one_before_it(tmp_path):
    w = str(tmp_path / "w")
    for stage, before in (("convert", "demos"), ("train_compvla", "convert"), ("train_pi0", "convert")):
        r = reproduce("--work", w, "--stages", stage)
        assert r.returncode == 2 and f"run the {before} stage first" in r.stderr, r.stderr
    for stage in ("select", "eval"):
        r = reproduce("--work", w, "--stages", stage)
        assert r.returncode == 2 and f"{stage}: no compvla checkpoint" in r.stderr, r.stderr
        assert "run train_compvla first" in r.stderr


def test_dry_run_names_every_command_with_held_out_seeds(tmp_path):
    r = reproduce("--work", str(tmp_path / "w"), "--dry-run", "--demos", "7", "--steps", "50")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    demos = [ln for ln in lines if ln.startswith("[demos] would run")]
    assert len(demos) == 4 and all("--episodes 7 --seed 1000" in ln and "--camera-size 64x64" in ln for ln in demos)
    assert any("[train_pi0] would run" in ln and "--baseline pi0" in ln and "--steps 50" in ln for ln in lines)
    cells = [ln for ln in lines if ln.startswith("[eval] would run: ")]
    (table,) = [ln for ln in lines if ln.startswith("[eval] would run (after joining")]
    # Table 1's 4 tasks for both policies, Tables 2 and 3's 4 ablations for CompVLA alone
    assert len(cells) == 12 and sum("--policy pi0:" in ln for ln in cells) == 4
    assert {ln.split("--ablation ")[1].split()[0] for ln in cells if "--policy pi0:" in ln} == {"none"}
    for ln in [*cells, table]:
        assert "--seed 0" in ln and "--perturb" in ln and "--episodes 20" in ln and "--max-seconds 20.0" in ln
    assert "--table" in table and "--policy compvla:" in table and "--policy pi0:" in table
    # validation: 50 steps save every 12; the candidates are the last and those nearest 3/4 and 1/2 of it
    select = [ln for ln in lines if ln.startswith("[select] would run: ")]
    assert len(select) == 2 * 3 * 4 and all("--seed 500 " in ln and "--episodes 5 " in ln for ln in select)
    steps = {ln.split("/checkpoints/")[1].split("/")[0] for ln in select}
    assert steps == {"000024", "000036", "000050"}
    assert not (tmp_path / "w").exists()


def test_every_training_seed_trains_each_model_and_the_selection_compares_them_all(tmp_path):
    w = tmp_path / "w"
    r = reproduce("--work", str(w), "--dry-run", "--tasks", "erase", "--steps", "50", "--train-seeds", "1000,7")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    for name in ("compvla", "pi0"):
        train = [ln for ln in lines if ln.startswith(f"[train_{name}] would run")]
        # lerobot's default seed keeps its run folder and command; another seed its own of both
        assert len(train) == 2 and f"--out {w}/runs/{name} " in train[0] and "--seed" not in train[0], train
        assert f"--out {w}/runs/{name}_s7 " in train[1] and "--seed 7" in train[1], train
        select = [ln for ln in lines if ln.startswith("[select] would run: ") and f"--policy {name}:" in ln]
        assert len(select) == 2 * 3 and sum(f"{w}/runs/{name}_s7/checkpoints/" in ln for ln in select) == 3
        assert sum(f"--out {w}/select/cells/{name}_s7_0000" in ln for ln in select) == 3


def test_a_training_done_for_other_seeds_runs_again(tmp_path):
    w = tmp_path / "w"
    w.mkdir()
    done = {"seconds": 1.0, "bytes": 0, "output": "x", "finished": "now"}
    stages = ("demos", "convert", "train_compvla", "train_pi0", "select", "eval")
    (w / "stages.json").write_text(json.dumps({s: done for s in stages}))  # trained with the default seed
    r = reproduce("--work", str(w), "--dry-run", "--train-seeds", "1000")
    assert r.returncode == 0 and r.stdout.count("done already") == 6, r.stdout
    r = reproduce("--work", str(w), "--dry-run", "--train-seeds", "1000,3")
    ran = {ln.split("]")[0][1:] for ln in r.stdout.splitlines() if "would run" in ln}
    assert ran == {"train_compvla", "train_pi0", "select", "eval"}, r.stdout


def test_a_stage_run_again_runs_the_ones_after_it(tmp_path):
    w = tmp_path / "w"
    w.mkdir()
    done = {"seconds": 1.0, "bytes": 0, "output": "x", "finished": "now"}
    stages = ("demos", "convert", "train_compvla", "train_pi0", "select", "eval")
    (w / "stages.json").write_text(json.dumps({s: done for s in stages}))
    r = reproduce("--work", str(w), "--dry-run")
    assert r.returncode == 0 and r.stdout.count("done already") == 6 and "would run" not in r.stdout, r.stdout
    r = reproduce("--work", str(w), "--dry-run", "--redo", "train_pi0")
    ran = {ln.split("]")[0][1:] for ln in r.stdout.splitlines() if "would run" in ln}
    # the other training is not the redone one's input: it stays done
    assert ran == {"train_pi0", "select", "eval"} and "[train_compvla] done already" in r.stdout, r.stdout


def test_demos_and_convert_run_and_are_skipped_when_done(tmp_path):
    w = tmp_path / "w"
    r = reproduce("--work", str(w), "--tasks", "erase", "--demos", "1", "--stages", "demos,convert")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    stages = json.loads((w / "stages.json").read_text())
    assert set(stages) == {"demos", "convert"} and all(s["bytes"] > 0 for s in stages.values())
    info = json.loads((w / "dataset" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and "observation.images.wrist" in info["features"]
    assert info["features"]["observation.images.wrist"]["shape"][:2] == [64, 64]
    r = reproduce("--work", str(w), "--tasks", "erase", "--demos", "1", "--stages", "demos,convert")
    assert r.returncode == 0 and r.stdout.count("done already") == 2, r.stdout


@pytest.mark.timeout(900)  # six stages of real processes: a few minutes on a loaded 2-core host
def test_the_whole_chain_runs_from_nothing_and_builds_the_table_from_the_cells_journals(tmp_path):
    """Every stage on a tiny scale: one demonstration, two training seeds a model of two steps
    each, one episode a cell."""
    w = tmp_path / "w"
    args = ["--work", str(w), "--tasks", "erase", "--demos", "1", "--steps", "2", "--episodes", "1",
            "--select-episodes", "1", "--max-seconds", "0.5", "--device", "cpu", "--train-seeds", "1000,5"]  # fmt: skip
    r = reproduce(*args)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert set(json.loads((w / "stages.json").read_text())) == {"demos", "convert", "train_compvla", "train_pi0",
                                                                "select", "eval"}  # fmt: skip
    # both trainings ran at once (--jobs 2): each started before the other finished
    out = r.stdout
    assert out.index("[train_pi0] starting") < out.index("[train_compvla] finished")
    cells = sorted(p.name for p in (w / "eval" / "cells").iterdir())
    assert cells == ["compvla_erase_no_virtual", "compvla_erase_none", "compvla_erase_position", "pi0_erase_none"]
    journal = [json.loads(ln) for ln in (w / "eval" / "erase" / "episodes.jsonl").read_text().splitlines()]
    assert len(journal) == 4
    # the table ran no episode again: each was taken from the joined journal
    assert r.stderr.count("recorded in") == 4, r.stderr[-3000:]
    results = json.loads((w / "eval" / "erase" / "results.json").read_text())
    ran = {(x["policy"].split(":")[0], x["ablation"]) for x in results["runs"] if not x["unsupported"]}
    assert ran == {("compvla", "none"), ("compvla", "no_virtual"), ("compvla", "position"), ("pi0", "none")}
    assert "Table 2" in out and "4 episode(s) joined" in out
    # two steps save two checkpoints a run: the selection ran both of each seed's run on the validation seed
    assert sorted(p.name for p in (w / "select" / "cells").iterdir()) == sorted(
        f"{run}_00000{step}_erase" for run in ("compvla", "compvla_s5", "pi0", "pi0_s5") for step in (1, 2)
    )
    for name in ("compvla", "pi0"):  # the second seed's run trained with lerobot's seed 5
        assert json.loads((w / "runs" / f"{name}_s5" / "checkpoints" / "last" / "pretrained_model"
                           / "train_config.json").read_text())["seed"] == 5  # fmt: skip
    chosen = json.loads((w / "select" / "selected.json").read_text())
    assert chosen["seed"] == 500 and set(chosen["compvla"]["scores"]) == {"1", "2", "s5/1", "s5/2"}
    for name in ("compvla", "pi0"):
        assert {x["policy"] for x in results["runs"] if x["policy"].startswith(name)} == {
            f"{name}:{chosen[name]['checkpoint']}"}  # fmt: skip
    r = reproduce(*args)
    assert r.returncode == 0 and r.stdout.count("done already") == 6, r.stdout


def _load_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("reproduce_script", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_joining_keeps_each_episode_once_and_skips_a_cut_off_line(tmp_path):
    mod = _load_script()
    cells, out = tmp_path / "cells", tmp_path / "eval"

    def line(policy, task, seed):
        return json.dumps({"policy": policy, "task": task, "ablation": "none", "settings": {},
                           "episode": {"seed": seed}})  # fmt: skip

    (cells / "a").mkdir(parents=True)
    (cells / "b").mkdir()
    (cells / "a" / "episodes.jsonl").write_text(f"{line('p', 'erase', 0)}\n{line('p', 'erase', 1)}\n")
    (cells / "b" / "episodes.jsonl").write_text(f"{line('p', 'pivot', 0)}\n{line('p', 'pivot', 1)[:30]}")
    out.mkdir()
    (out / "episodes.jsonl").write_text(f"{line('p', 'erase', 1)}\n")  # joined before
    assert mod.join_journals(cells, out) == 3
    keys = [
        (e["task"], e["episode"]["seed"])
        for e in map(json.loads, (out / "episodes.jsonl").read_text().split("\n")[:-1])
    ]
    assert sorted(keys) == [("erase", 0), ("erase", 1), ("pivot", 0)]
    assert mod.join_journals(cells, tmp_path / "erase_only", task="erase") == 2


def test_candidates_are_the_last_checkpoint_and_evenly_back_to_half_way():
    mod = _load_script()
    saved = list(range(500, 6001, 500))
    assert mod.candidate_steps(saved, 4) == [3000, 4000, 5000, 6000]
    assert mod.candidate_steps(saved, 3) == [3000, 4500, 6000]
    assert mod.candidate_steps(saved, 1) == [6000]
    assert mod.candidate_steps([1, 2], 4) == [1, 2]
    assert mod.candidate_steps([], 4) == []


def test_the_best_mean_over_tasks_is_chosen_and_a_tie_goes_to_the_later_step(tmp_path, capsys):
    mod = _load_script()
    args = mod.parse_args(["--work", str(tmp_path), "--tasks", "erase,pivot", "--candidates", "2"])
    metrics = {("compvla", 3000): (0.9, 0.6), ("compvla", 6000): (0.7, 0.2), ("pi0", 3000): (0.1, 0.0),
               ("pi0", 6000): (0.0, 0.1)}  # fmt: skip
    for (name, step), values in metrics.items():
        (tmp_path / "runs" / name / "checkpoints" / f"{step:06d}" / "pretrained_model").mkdir(parents=True)
        (tmp_path / "runs" / name / "checkpoints" / f"{step:06d}" / "pretrained_model" / "config.json").write_text("{}")
        for task, m in zip(("erase", "pivot"), values, strict=True):
            cell = tmp_path / "select" / "cells" / f"{name}_{step:06d}_{task}"
            cell.mkdir(parents=True)
            (cell / "results.json").write_text(json.dumps({"runs": [{"metric_mean": m}]}))
    record = mod.choose_checkpoints(args)
    assert record["compvla"]["step"] == 3000 and record["compvla"]["scores"]["3000"]["mean"] == pytest.approx(0.75)
    assert record["pi0"]["step"] == 6000  # 0.05 each: the later one
    assert mod.model_checkpoint(args, "compvla") == tmp_path / "runs/compvla/checkpoints/003000/pretrained_model"
    assert "compvla: step 3000 0.750, step 6000 0.450 -> step 3000" in capsys.readouterr().out
    (tmp_path / "select" / "cells" / "pi0_006000_pivot" / "results.json").unlink()
    with pytest.raises(mod.ReproduceError, match="no result for pi0 step 6000 on pivot"):
        mod.choose_checkpoints(args)


def test_the_best_candidate_of_any_training_seed_is_chosen_and_a_tie_goes_to_the_seed_given_first(tmp_path, capsys):
    mod = _load_script()
    args = mod.parse_args(["--work", str(tmp_path), "--tasks", "erase", "--candidates", "2", "--train-seeds", "1000,2"])
    metrics = {("compvla", 3000): 0.9, ("compvla", 6000): 0.2, ("compvla_s2", 3000): 0.4, ("compvla_s2", 6000): 1.0,
               ("pi0", 3000): 0.0, ("pi0", 6000): 0.1, ("pi0_s2", 3000): 0.0, ("pi0_s2", 6000): 0.1}  # fmt: skip
    for (run, step), m in metrics.items():
        model = tmp_path / "runs" / run / "checkpoints" / f"{step:06d}" / "pretrained_model"
        model.mkdir(parents=True)
        (model / "config.json").write_text("{}")
        cell = tmp_path / "select" / "cells" / f"{run}_{step:06d}_erase"
        cell.mkdir(parents=True)
        (cell / "results.json").write_text(json.dumps({"runs": [{"metric_mean": m}]}))
    record = mod.choose_checkpoints(args)
    assert record["compvla"]["step"] == 6000 and record["compvla"]["train_seed"] == 2
    assert set(record["compvla"]["scores"]) == {"3000", "6000", "s2/3000", "s2/6000"}
    assert mod.model_checkpoint(args, "compvla") == tmp_path / "runs/compvla_s2/checkpoints/006000/pretrained_model"
    assert record["pi0"]["train_seed"] == 1000 and record["pi0"]["step"] == 6000  # 0.1 twice at 6000: the first seed
    out = capsys.readouterr().out
    assert "compvla: step 3000 0.900, step 6000 0.200, seed 2 step 3000 0.400, seed 2 step 6000 1.000" in out
    assert "-> seed 2 step 6000" in out
    (tmp_path / "select" / "cells" / "compvla_s2_003000_erase" / "results.json").unlink()
    with pytest.raises(mod.ReproduceError, match="no result for compvla seed 2 step 3000 on erase"):
        mod.choose_checkpoints(args)
