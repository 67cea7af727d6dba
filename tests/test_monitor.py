"""`compvla topics` against a live publisher in another process."""

import json

from compvla_test_support import PUBLISHER, script, wait_until


def run(procs, *args, timeout=30):
    p = procs.start(script("compvla"), "topics", *args)
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 0, err
    return out


def test_list_shows_live_service_and_key(procs):
    pub = procs.python(PUBLISHER, "--rate", "20", "--seconds", "60", "--service", "monpub")
    listing = {}

    def listed():
        listing.update(json.loads(run(procs, "list", "--json", "--window", "1.0")))
        state = listing["keys"].get("compvla/fr3/robot/state", {})
        # Once listed, the publisher needs a moment to see the monitor's subscription and start.
        return "monpub" in listing["services"] and state.get("rate_hz", 0) >= 10

    assert wait_until(listed, 30, step=0.1)
    assert listing["services"]["monpub"]["state"] == "ok"
    info = listing["keys"]["compvla/fr3/robot/state"]
    assert info["type"] == "RobotState"
    assert 10 <= info["rate_hz"] <= 30
    pub.terminate()


def test_hz_measures_a_100hz_publisher_within_10_percent(procs):
    pub = procs.python(PUBLISHER, "--rate", "100", "--seconds", "60")
    stats = json.loads(run(procs, "hz", "robot/state", "--duration", "4", "--window", "3", "--json"))
    assert stats["count"] > 200, stats
    assert abs(stats["rate_hz"] - 100.0) <= 10.0, stats
    assert stats["jitter_std_ms"] >= 0 and stats["bandwidth_Bps"] > 0
    pub.terminate()


def test_hz_text_output(procs):
    pub = procs.python(PUBLISHER, "--rate", "50", "--seconds", "60")
    out = run(procs, "hz", "compvla/fr3/robot/state", "--duration", "3")
    assert "Hz" in out and "jitter" in out
    pub.terminate()


def test_echo_decodes_and_summarises(procs):
    pub = procs.python(PUBLISHER, "--rate", "50", "--seconds", "60")
    out = run(procs, "echo", "robot/state", "-n", "2", "--timeout", "20")
    assert out.count("--- compvla/fr3/robot/state") == 2
    body = json.loads(out.split("--- compvla/fr3/robot/state")[1])
    assert body["type"] == "RobotState"
    assert body["q"] == [body["q"][0]] * 7  # short arrays are shown whole
    raw = run(procs, "echo", "robot/state", "-n", "1", "--raw", "--timeout", "20")
    assert bytes.fromhex(raw.splitlines()[1])[:1] == b"\x83"  # a msgpack map of three: the envelope
    pub.terminate()


def test_echo_reports_invalid_payloads_and_keeps_going(procs):
    pub = procs.python(PUBLISHER, "--rate", "50", "--seconds", "60", "--bad-every", "2")
    out = run(procs, "echo", "robot/state", "-n", "4", "--timeout", "20")
    assert '"invalid"' in out and '"RobotState"' in out
    pub.terminate()


def test_echo_times_out_cleanly(procs):
    p = procs.start(script("compvla"), "topics", "echo", "nothing/here", "--timeout", "1")
    _, err = p.communicate(timeout=20)
    assert p.returncode == 1 and "no message on compvla/fr3/nothing/here" in err
