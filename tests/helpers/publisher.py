"""Test peer: a service that publishes RobotState on robot/state at a fixed rate.

python -m tests.helpers.publisher --rate 100 --seconds 5 [--service NAME] [--bad-every N]
Zenoh settings come from the COMPVLA_* environment, as for every service.
"""

import argparse
import sys
import time

import numpy as np

from shared.logs import setup_logging
from shared.messages import RobotState
from shared.pubsub import MessagePublisher
from shared.service import ServiceRuntime
from shared.session import settings_from_env


def state(i: int) -> RobotState:
    return RobotState(
        stamp_ns=time.time_ns(),
        q=np.full(7, float(i)),
        dq=np.zeros(7),
        tau_measured=np.zeros(7),
        tcp_pose=[0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0],
        tcp_twist=np.zeros(6),
        wrench_tcp=np.zeros(6),
        gripper_width=0.04,
        mode="test",
    )


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--count", type=int, default=0)
    p.add_argument("--service", default="testpub")
    p.add_argument("--bad-every", type=int, default=0, help="every Nth payload is garbage")
    args = p.parse_args()
    setup_logging(args.service)
    with ServiceRuntime(args.service, settings_from_env()) as rt:
        pub = MessagePublisher(rt.session, rt.keys.robot_state, first_put_wait_s=10.0, stop_event=rt.stop_event)
        rt.set_health("ok", rate_hz=args.rate)
        period = 1.0 / args.rate
        start = next_t = time.monotonic()
        i = 0
        while not rt.stop_event.is_set() and time.monotonic() - start < args.seconds:
            if args.bad_every and i % args.bad_every == args.bad_every - 1:
                pub.put_bytes(b"\x93garbage")
            else:
                pub.put(state(i))
            i += 1
            if args.count and i >= args.count:
                break
            next_t += period
            if next_t < time.monotonic() - period:
                next_t = time.monotonic()  # the first put waited for a subscriber: no catch-up burst
            delay = next_t - time.monotonic()
            if delay > 0:
                rt.stop_event.wait(delay)
        print(f"published {i}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
