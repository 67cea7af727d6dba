"""Console scripts: --help everywhere, honest stubs, and an edge host without torch."""

import subprocess
import sys

import pytest
from compvla_test_support import ROOT, script
from fixtures.processes import block_imports_prelude

SCRIPTS = [
    "compvla",
    "compvla-sim",
    "compvla-controller",
    "compvla-policy",
    "compvla-recorder",
    "compvla-gateway",
    "compvla-router",
]


@pytest.mark.parametrize("name", SCRIPTS)
def test_help(name):
    r = subprocess.run([script(name), "--help"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_umbrella_subcommands_help():
    for args in (
        ["topics", "--help"],
        ["topics", "list", "--help"],
        ["topics", "echo", "--help"],
        ["topics", "hz", "--help"],
        ["up", "--help"],
        ["eval", "--help"],
    ):
        r = subprocess.run([script("compvla"), *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    r = subprocess.run([script("compvla"), "eval"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "give --task TASK" in r.stderr  # a clear error, not a traceback


def test_bad_zenoh_config_is_a_clear_error(tmp_path):
    r = subprocess.run(
        [script("compvla"), "topics", "list", "--zenoh-config", str(tmp_path / "nope.json5")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "does not exist" in r.stderr


BLOCK_TORCH = block_imports_prelude("edge host")


@pytest.mark.parametrize(
    "module",
    ["services.controller.cli", "services.sim.cli", "services.gateway.cli", "services.router.cli", "services.cli.main"],
)
def test_edge_services_run_without_torch(module):
    # Import every module of the service package, then run its entry point, with torch unimportable.
    pkg = module.rsplit(".", 1)[0]
    code = (
        BLOCK_TORCH
        + f"""
import pkgutil, importlib
import {pkg} as pkg
for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):
    importlib.import_module(m.name)
import shared, shared.codec, shared.se3, shared.compliance, shared.session, shared.pubsub, shared.service
sys.argv = ['x', '--help']
try:
    runpy.run_module('{module}', run_name='__main__')
except SystemExit as e:
    sys.exit(e.code)
"""
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert "usage:" in r.stdout


def test_the_torch_blocker_works():
    r = subprocess.run([sys.executable, "-c", BLOCK_TORCH + "import torch"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "must not be imported" in r.stderr
