"""Test client: puts numbered samples on some keys, as whatever identity the environment logs in with.

python tests/helpers/role_client.py --count 20 --rate 20 policy/chunk [task/command ...]

Zenoh settings (config file, mode, connect, COMPVLA_ZENOH_USER / COMPVLA_ZENOH_PASSWORD_FILE) come
from the COMPVLA_* environment, as for every service. Each round puts sample i on every key, in the
order given, with the payload `<label>:<key>:<i>`; since one session's samples reach a subscriber in
order, a later key's sample i arriving means the earlier keys' sample i got through unless dropped
on the way. Waits for a router, then for a subscriber on the first key, before the first round.
Exit status 0 when all rounds were put, 3 when no router was reached or nobody subscribed in time.
"""

import argparse
import sys
import time

from shared.discovery import wait_connected
from shared.session import ConfigError, session_scope, settings_from_env


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("keys", nargs="+", help="keys under the prefix, e.g. policy/chunk")
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--label", default="", help="payload label (default: COMPVLA_ZENOH_USER)")
    p.add_argument("--wait-s", type=float, default=20.0, help="longest wait for the router and a subscriber")
    p.add_argument("--linger-s", type=float, default=0.3, help="stay connected this long after the last round")
    args = p.parse_args()
    settings = settings_from_env()
    label = args.label or settings.user or "anonymous"
    try:
        with session_scope(settings) as s:
            if not wait_connected(s, timeout_s=args.wait_s):
                print("no router", flush=True)
                return 3
            keys = [settings.keys.resolve(k) for k in args.keys]
            pubs = [s.declare_publisher(k) for k in keys]
            deadline = time.monotonic() + args.wait_s
            while not pubs[0].matching_status.matching:
                if time.monotonic() > deadline:
                    print(f"nobody subscribed to {keys[0]}", flush=True)
                    return 3
                time.sleep(0.02)
            for i in range(args.count):
                for key, pub in zip(keys, pubs, strict=True):
                    pub.put(f"{label}:{settings.keys.relative(key)}:{i}".encode())
                time.sleep(1.0 / args.rate)
            time.sleep(args.linger_s)  # the last samples leave before the session closes
            for pub in pubs:
                pub.undeclare()
            print(f"put {args.count} rounds", flush=True)
    except ConfigError as exc:
        print(f"cannot connect: {exc}", flush=True)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
