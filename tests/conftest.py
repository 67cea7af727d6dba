import os

# MuJoCo picks its GL backend when first imported: headless EGL for every test.
os.environ.setdefault("MUJOCO_GL", "egl")

import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402
from compvla_test_support import ROOT, free_port  # noqa: E402


@pytest.fixture(autouse=True)
def zenoh_env(monkeypatch):
    """Every test gets an isolated loopback zenoh 'network': its own rendezvous port."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("COMPVLA_")}
    env.update(COMPVLA_ZENOH_PORT=str(port), PYTHONUNBUFFERED="1")
    for k in [k for k in os.environ if k.startswith("COMPVLA_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("COMPVLA_ZENOH_PORT", str(port))
    return env


class Procs:
    def __init__(self, env):
        self.env = env
        self.procs: list[subprocess.Popen] = []

    def start(self, *args, env=None, preexec_fn=None) -> subprocess.Popen:
        p = subprocess.Popen(
            list(args),
            env={**self.env, **(env or {})},
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=preexec_fn,
        )
        self.procs.append(p)
        return p

    def python(self, *args, env=None) -> subprocess.Popen:
        return self.start(sys.executable, *args, env=env)

    def stop_all(self):
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10
        for p in self.procs:
            try:
                p.communicate(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()


@pytest.fixture
def procs(zenoh_env):
    ps = Procs(zenoh_env)
    yield ps
    ps.stop_all()


@pytest.fixture
def franky_sims():
    """`franky_sims()` starts franky-sim's libfranka server on a loopback address of its own
    (tests/fixtures/franky.py), `franky_sims(n)` n of them at once (a list), `preexec_fn` as
    Popen's and `slowdown` as FrankySim's; the test is skipped, with the server's output, where
    franky-sim cannot run. Every server is stopped at teardown."""
    from fixtures.franky import FrankySim, FrankySimUnavailable, franky_sim_missing, free_loopback_address

    started: list[FrankySim] = []

    def start(count: int | None = None, preexec_fn=None, slowdown: float = 1.0):
        why = franky_sim_missing()
        if why is not None:
            pytest.skip(why)
        addrs: set[str] = set()
        while len(addrs) < (count or 1):
            addrs.add(free_loopback_address())
        sims = [FrankySim(a, preexec_fn=preexec_fn, slowdown=slowdown) for a in sorted(addrs)]
        started.extend(sims)
        try:
            for sim in sims:
                sim.wait_ready()
        except FrankySimUnavailable as exc:
            pytest.skip(str(exc))
        return sims[0] if count is None else sims

    yield start
    for sim in started:
        sim.stop()


@pytest.fixture(scope="session")
def erase_demos(tmp_path_factory):
    """Two recorded erase demonstrations (seeds 3 and 4; cameras front and wrist at 10 Hz): (mcap_dir, dataset_dir).

    Recorded once per test session through the real path (tests/demos_support.py) and shared
    by the converter, replay/eval and training tests."""
    from demos_support import convert_demos, record_demos

    mcap = record_demos(tmp_path_factory.mktemp("erase_mcap"))
    return mcap, convert_demos(mcap, tmp_path_factory.mktemp("erase_ds") / "erase_demos")


@pytest.fixture(scope="module")
def kin():
    """The controller's pinocchio model of the FR3 (state: the last `update`), one per test module."""
    from shared.kinematics import FR3Kinematics

    return FR3Kinematics()
