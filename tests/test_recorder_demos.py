"""Scripted operators through the teleop interface: each sim task's demonstration succeeds.

(`test_recorder_convert.py` records and converts an erase demonstration with cameras; here the
other tasks, without cameras, to the recorded outcome.)
"""

import os
import subprocess

import pytest
from compvla_test_support import ROOT, free_port, script
from mcap.reader import make_reader


@pytest.mark.parametrize("task", ["pivot", "cup_dispense", "pick_place"])
def test_scripted_demonstration_succeeds_and_is_recorded(task, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPVLA_")}
    env.update(COMPVLA_ZENOH_PORT=str(free_port()), PYTHONUNBUFFERED="1")
    cmd = [script("compvla-recorder"), "demos", "--task", task, "--episodes", "1", "--seed", "5"]
    cmd += ["--out", str(tmp_path), "--cameras", "", "--log-level", "warning"]
    run = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, timeout=150)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "1/1 demonstrations succeeded" in run.stdout, run.stderr[-2000:]
    (path,) = tmp_path.glob("*.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["episode"]
        topics = {ch.topic.split("/", 2)[2] for _, ch, _ in reader.iter_messages()}
    assert meta["outcome"] == "succeeded" and meta["task"] == task and meta["seed"] == "5"
    assert {"robot/state", "ft/raw", "teleop/target", "scene/objects", "task/status"} <= topics


def test_converted_pick_and_place_commands_the_squeeze_not_the_measured_width(tmp_path):
    """The action's gripper is the operator's command: fingers closed on the 4 cm cube measure
    4 cm while the command (0) squeezes it. Replaying the measured width would drop the cube."""
    import numpy as np
    import pyarrow.parquet as pq
    from demos_support import convert_demos, record_demos

    from shared import dataset as ds

    mcap = record_demos(tmp_path / "mcap", task="pick_place", seeds=(7,), cameras=())
    root = convert_demos(mcap, tmp_path / "ds")
    table = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0]).to_pandas()
    state, action = np.stack(table[ds.STATE_KEY].to_numpy()), np.stack(table[ds.ACTION_KEY].to_numpy())
    holding = action[:-1, ds.GRIPPER] == 0.0  # commanded closed
    assert holding.sum() >= 10
    assert np.median(state[1:][holding, 12]) > 0.03  # measured: the cube between the fingers
