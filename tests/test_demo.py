"""The README's main job: `compvla demo` runs one erase episode end to end and succeeds."""

import subprocess

from compvla_test_support import script


def test_demo_erases_the_board(zenoh_env):
    r = subprocess.run([script("compvla"), "demo"], capture_output=True, text=True, timeout=180, env=zenoh_env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "scripted policy (no checkpoint given)" in r.stdout
    assert "episode: erase -> succeeded" in r.stdout and "metric 100%" in r.stdout
