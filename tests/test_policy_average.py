"""`compvla-policy average`: the mean of several checkpoints' weights, served like any checkpoint;
inputs that are not one model of one dataset are refused, naming the input."""

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("lerobot")

from compvla_test_support import ROOT  # noqa: E402

SHIPPED = ROOT / "checkpoints" / "compvla-small"


def checkpoint(tmp_path, name: str, scale: float, src=SHIPPED):
    """A lerobot checkpoint directory (RUN/checkpoints/STEP/pretrained_model) with src's weights x scale."""
    from safetensors.torch import load_file, save_file

    root = tmp_path / name / "pretrained_model"
    shutil.copytree(src, root)
    weights = load_file(root / "model.safetensors")
    save_file({k: v * scale for k, v in weights.items()}, root / "model.safetensors")
    return root.parent


def test_the_average_is_the_mean_of_the_weights_and_serves(tmp_path):
    from safetensors.torch import load_file
    from test_shipped_checkpoint import observe

    from services.policy.cli import main
    from services.policy.model_backend import load_model_backend

    a, b, c = (checkpoint(tmp_path, f"{i:06d}", s) for i, s in ((1, 1.0), (2, 0.5), (3, 1.5)))
    out = tmp_path / "avg"
    assert main(["average", str(a), str(b), str(c), "--out", str(out)]) == 0
    mean = load_file(out / "model.safetensors")
    ref = load_file(SHIPPED / "model.safetensors")
    assert mean.keys() == ref.keys()
    for name, t in ref.items():  # (1 + 0.5 + 1.5) / 3 = 1
        assert mean[name].dtype == t.dtype
        np.testing.assert_allclose(mean[name].numpy(), t.numpy(), rtol=1e-6, atol=1e-7, err_msg=name)
    inputs = json.loads((out / "averaged_from.json").read_text())["inputs"]
    assert inputs == [str((p / "pretrained_model").resolve()) for p in (a, b, c)]
    assert not (tmp_path / "avg.partial").exists()

    # Served like any checkpoint, it plans what the checkpoint it equals plans (the same noise).
    plans = []
    for path in (out, SHIPPED):
        backend = load_model_backend("compvla", str(path), "cpu")
        obs = observe(backend, "erase")
        backend.start_episode("erase", obs.instruction, seed=0)
        plans.append(backend.infer(obs))
    for field in ("twists", "stiffness", "displacement"):
        np.testing.assert_allclose(getattr(plans[0], field), getattr(plans[1], field), rtol=1e-3, atol=1e-4)


def test_inputs_that_are_not_one_model_of_one_dataset_are_refused(tmp_path, capsys):
    from safetensors.torch import load_file, save_file

    from services.policy.average import AverageError, average

    a, b = checkpoint(tmp_path, "a", 1.0), checkpoint(tmp_path, "b", 1.0)
    cases = {}
    cases["one"] = ([a], "two or more")
    cases["twice"] = ([a, a / "pretrained_model"], "given twice")
    cases["missing"] = ([a, tmp_path / "nothere"], "nothere: not a checkpoint")
    pi0 = checkpoint(tmp_path, "pi0", 1.0, src=ROOT / "checkpoints" / "pi0-small")
    cases["variant"] = ([a, pi0], "config.json differs")
    stats = checkpoint(tmp_path, "stats", 1.0)
    for f in (stats / "pretrained_model").glob("policy_preprocessor*.safetensors"):
        save_file({k: v + 1 for k, v in load_file(f).items()}, f)
    cases["stats"] = ([a, stats], "normalisation statistics differ")
    renamed = checkpoint(tmp_path, "renamed", 1.0)
    weights = load_file(renamed / "pretrained_model" / "model.safetensors")
    name = next(iter(weights))
    weights["renamed." + name] = weights.pop(name)
    save_file(weights, renamed / "pretrained_model" / "model.safetensors")
    cases["names"] = ([a, renamed], "differ from")
    for case, (inputs, message) in cases.items():
        with pytest.raises(AverageError, match=message):
            average(inputs, tmp_path / f"out_{case}")
        assert not (tmp_path / f"out_{case}").exists(), case
    with pytest.raises(AverageError, match="exists"):
        average([a, b], a)

    from services.policy.cli import main

    assert main(["average", str(a), str(tmp_path / "nothere"), "--out", str(tmp_path / "o")]) == 2
    assert "compvla-policy average:" in capsys.readouterr().err
