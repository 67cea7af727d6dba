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
