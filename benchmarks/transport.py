"""MotionChunk transport: zenoh + msgpack (ours) against pickle over gRPC (LeRobot async inference).

    python benchmarks/transport.py [--quick]

Zenoh: a policy-like publisher (this process) and a controller-like subscriber (a second
process) on loopback. Latency is publish-to-callback: from just before `encode` in the
publisher to the end of `decode` in the subscriber's callback, so it includes both codecs.
Paced at 10 Hz (the policy's rate) and back-to-back: "burst" sends each chunk as soon as the
previous one has been delivered (an acknowledgement on a side key, outside the measured span),
so the link never idles and no queue builds; "flood" sends without waiting and reports the
sustained throughput in chunks per second.

Two link conditions, both reported. "idle": only chunks cross the link, every thread sleeps
100 ms between them, and on this VM each wake-up of a parked thread costs hundreds of us.
"loaded" (the headline `paced_*`): the deployment's traffic, the controller publishing
RobotState at 100 Hz back to the policy host while chunks flow. The gRPC peer gets the same
100 Hz return traffic the way LeRobot's robot client sends it (one `SendObservations`
stream of pickled bytes per observation).

The platform's floor, in the same run and under both link conditions: 30 raw bytes (a
timestamp) on their own key, same session, same pacing, no codec and no validation. What the
chunk path costs above it (`paced_p99_over_floor`) is ours; the floor itself is the machine's
wake-up and zenoh's loopback path.

gRPC peer, in the same run: LeRobot 0.6.1's own AsyncInference stubs. A policy-server
process answers `GetActions` with `pickle.dumps(list[TimedAction])`, the actions being row
views of one tensor holding the same chunk numbers, as LeRobot's server builds them; this
process is the robot client calling at 10 Hz and unpickling. Latency is from just before
`pickle.dumps` on the server to the end of `pickle.loads` on the client (the same span).

The last line printed is a JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # tests/fixtures: the message builders

from shared import se3  # noqa: E402
from shared.codec import encode  # noqa: E402
from shared.messages import CHUNK_DT_S, CHUNK_HORIZON, MotionChunk  # noqa: E402

T = CHUNK_HORIZON
PHASES = ("warmup", "idle", "floor-idle", "loaded-warmup", "loaded", "floor-loaded", "burst", "flood")
FLOOR_KEY = "bench/floor"


def make_chunk() -> MotionChunk:
    rng = np.random.default_rng(1)
    twists = rng.normal(scale=0.05, size=(T, 6))
    start = np.array([0.45, 0.0, 0.35, 0.0, 1.0, 0.0, 0.0])
    poses = np.stack(
        [se3.matrix_to_pose(P) for P in se3.integrate_body_twists(se3.pose_to_matrix(start), twists, CHUNK_DT_S)]
    )
    return MotionChunk(
        seq=0,
        stamp_ns=0,
        obs_stamp_ns=0,
        task_id="bench",
        policy="bench",
        start_pose=start,
        twists=twists,
        poses=poses,
        gripper=np.full(T, 0.04),
        stiffness=np.tile([30, 30, 30, 200, 500, 500.0], (T, 1)),
        displacement=rng.normal(scale=0.01, size=(T, 6)),
    )


def chunk_matrix(chunk: MotionChunk) -> np.ndarray:
    """The chunk's numbers as one (T, 26) array: what LeRobot would ship as its action tensor."""
    return np.concatenate(
        [chunk.twists, chunk.poses, chunk.gripper[:, None], chunk.stiffness, chunk.displacement], axis=1
    )


def percentiles(us: list[float]) -> dict:
    a = np.asarray(us)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": len(a)}


def pace(period_s: float, n: int):
    """Yield n times at absolute multiples of the period (no drift)."""
    next_t = time.monotonic()
    for i in range(n):
        delay = next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        yield i
        next_t += period_s


# --- codec alone ----------------------------------------------------------------------------
def bench_codec(cold_n: int) -> dict:
    """Decode time of one chunk in a tight loop (warm caches) and after 100 ms asleep (cold),
    the situation of every 10 Hz message: it shows how much of the paced latency is the
    machine waking up rather than the transport."""
    from shared.codec import decode

    payload = encode(make_chunk())
    t0 = time.perf_counter_ns()
    for _ in range(2000):
        decode(payload)
    warm = (time.perf_counter_ns() - t0) / 2000 / 1e3
    cold = []
    for _ in range(cold_n):
        time.sleep(0.1)
        t0 = time.perf_counter_ns()
        decode(payload)
        cold.append((time.perf_counter_ns() - t0) / 1e3)
    return {"warm_us": warm, "cold": percentiles(cold)}


# --- zenoh ---------------------------------------------------------------------------------
def zenoh_subscriber(expected: int, timeout_s: float) -> None:
    """Child: decode each chunk in the callback, record latency per phase, print JSON at the end."""
    import threading

    from fixtures.messages import robot_state

    from shared.keys import Keys
    from shared.pubsub import MessagePublisher, subscribe
    from shared.session import session_scope

    lat: dict[str, list[float]] = {p: [] for p in PHASES}
    flood_t: list[int] = []
    done, loaded = threading.Event(), threading.Event()
    count = [0]

    def on_chunk(msg: MotionChunk, _sample) -> None:
        now = time.time_ns()
        lat[msg.task_id].append((now - msg.stamp_ns) / 1e3)
        if msg.task_id == "burst":
            ack.put(str(msg.seq))
        elif msg.task_id == "flood":
            flood_t.append(now)
        if msg.task_id.startswith("loaded"):
            loaded.set()
        count[0] += 1
        if count[0] >= expected:
            done.set()

    def on_floor(sample) -> None:
        # The platform's floor: 30 bytes, no codec, no pydantic, same link and pacing.
        now = time.time_ns()
        phase, stamp = bytes(sample.payload.to_bytes()).split(b" ")
        lat[phase.decode()].append((now - int(stamp)) / 1e3)
        count[0] += 1
        if count[0] >= expected:
            done.set()

    def state_stream(pub: MessagePublisher) -> None:
        loaded.wait()
        for _ in pace(0.01, 1 << 30):
            if done.is_set():
                return
            pub.put(robot_state(time.time_ns(), tcp_pose=(0.4, 0, 0.3, 1, 0, 0, 0)))

    keys = Keys.for_robot()
    with session_scope() as s:
        ack = s.declare_publisher(keys.key("bench", "ack"), express=True)
        sub = subscribe(s, keys.policy_chunk, MotionChunk, on_chunk)
        floor_sub = s.declare_subscriber(keys.key(*FLOOR_KEY.split("/")), on_floor)
        state_pub = MessagePublisher(s, keys.robot_state, first_put_wait_s=0)
        threading.Thread(target=state_stream, args=(state_pub,), daemon=True).start()
        print("ready", flush=True)
        done.wait(timeout_s)
        sub.undeclare()
        floor_sub.undeclare()
    lat["flood_rate"] = [(len(flood_t) - 1) / ((flood_t[-1] - flood_t[0]) / 1e9)] if len(flood_t) > 1 else [0.0]
    print(json.dumps(lat), flush=True)


def bench_zenoh(paced_n: int, burst_n: int, warmup_n: int, flood_n: int) -> dict:
    import threading

    import zenoh

    from shared.keys import Keys
    from shared.messages import RobotState
    from shared.pubsub import MessagePublisher, subscribe
    from shared.session import session_scope

    env = dict(os.environ)
    total = 2 * (warmup_n + 2 * paced_n) + burst_n + flood_n
    child = subprocess.Popen(
        [sys.executable, __file__, "--role", "zenoh-sub", "--expected", str(total)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert child.stdout.readline().strip() == "ready"
    template = make_chunk()
    states = [0]
    with session_scope() as s:
        # The policy side decodes the controller's state stream, as the inference service will.
        state_sub = subscribe(
            s, Keys.for_robot().robot_state, RobotState, lambda m, _: states.__setitem__(0, states[0] + 1)
        )
        pub = MessagePublisher(
            s,
            Keys.for_robot().policy_chunk,
            first_put_wait_s=10.0,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        floor_pub = s.declare_publisher(
            Keys.for_robot().key(*FLOOR_KEY.split("/")), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        acked = threading.Event()
        ack_sub = s.declare_subscriber(Keys.for_robot().key("bench", "ack"), lambda _s: acked.set())
        if not pub.wait_for_subscriber(10.0):
            raise RuntimeError("subscriber process never matched")
        time.sleep(0.2)
        seq = 0

        def send(phase: str) -> None:
            nonlocal seq
            msg = template.model_copy(update={"seq": seq, "task_id": phase})
            msg.stamp_ns = time.time_ns()
            pub.put_bytes(encode(msg))
            seq += 1

        phases = (
            ("warmup", warmup_n),
            ("idle", paced_n),
            ("floor-idle", paced_n),
            ("loaded-warmup", warmup_n),
            ("loaded", paced_n),
            ("floor-loaded", paced_n),
        )
        for phase, n in phases:
            for _ in pace(CHUNK_DT_S, n):
                if phase.startswith("floor"):
                    floor_pub.put(f"{phase} {time.time_ns()}".encode())
                else:
                    send(phase)
        for _ in range(burst_n):
            acked.clear()
            send("burst")
            if not acked.wait(2.0):
                raise RuntimeError("a burst chunk was not acknowledged")
        for _ in range(flood_n):
            send("flood")
        out, _ = child.communicate(timeout=120)
        pub.close()
        floor_pub.undeclare()
        state_sub.undeclare()
        ack_sub.undeclare()
    lat = json.loads(out.strip().splitlines()[-1])
    if states[0] == 0:
        raise RuntimeError("the state stream never arrived: the loaded condition did not happen")
    return {
        "idle": percentiles(lat["idle"]),
        "loaded": percentiles(lat["loaded"]),
        "floor-idle": percentiles(lat["floor-idle"]),
        "floor-loaded": percentiles(lat["floor-loaded"]),
        "burst": percentiles(lat["burst"]),
        "flood_rate": lat["flood_rate"][0],
        "payload_bytes": len(encode(template)),
    }


# --- gRPC (LeRobot async inference transport) ------------------------------------------------
def grpc_server(port: int) -> None:
    """Child: LeRobot's AsyncInference service answering GetActions with pickled TimedActions."""
    import pickle  # the peer's format, measured here, never used by the project
    from concurrent import futures

    import grpc
    import torch
    from lerobot.async_inference.helpers import TimedAction
    from lerobot.transport import services_pb2, services_pb2_grpc

    matrix = torch.from_numpy(chunk_matrix(make_chunk()))

    class Server(services_pb2_grpc.AsyncInferenceServicer):
        def SendObservations(self, request_iterator, context):  # noqa: N802
            data = b"".join(req.data for req in request_iterator)
            pickle.loads(data)  # noqa: S301 (the peer's own format)
            return services_pb2.Empty()

        def GetActions(self, request, context):  # noqa: N802 (gRPC method name)
            t0 = time.time()
            # As LeRobot's _time_action_chunk: one TimedAction per row view of the chunk tensor.
            chunk = [TimedAction(timestamp=t0 + i * CHUNK_DT_S, timestep=i, action=matrix[i]) for i in range(T)]
            return services_pb2.Actions(data=pickle.dumps(chunk))

    from lerobot.transport.utils import grpc_channel_options

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=grpc_channel_options())
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(Server(), server)
    server.add_insecure_port(f"127.0.0.1:{port}")
    server.start()
    print("ready", flush=True)
    sys.stdin.read()  # until the parent closes our stdin
    server.stop(0)


def bench_grpc(paced_n: int, warmup_n: int) -> dict:
    import pickle  # the peer's format, measured here, never used by the project
    import socket
    import threading

    import grpc
    import torch
    from lerobot.async_inference.helpers import TimedObservation
    from lerobot.transport import services_pb2, services_pb2_grpc
    from lerobot.transport.utils import grpc_channel_options, send_bytes_in_chunks

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    child = subprocess.Popen(
        [sys.executable, __file__, "--role", "grpc-server", "--port", str(port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout.readline().strip() == "ready"
        channel = grpc.insecure_channel(f"127.0.0.1:{port}", options=grpc_channel_options())
        stub = services_pb2_grpc.AsyncInferenceStub(channel)
        loaded, stop = threading.Event(), threading.Event()

        def observations() -> None:
            # LeRobot's robot client: one SendObservations stream per (pickled) observation.
            loaded.wait()
            state = {"observation.state": torch.zeros(7), "q": torch.zeros(7), "tau": torch.zeros(7)}
            for i in pace(0.01, 1 << 30):
                if stop.is_set():
                    return
                obs = TimedObservation(timestamp=time.time(), timestep=i, observation=state)
                stub.SendObservations(send_bytes_in_chunks(pickle.dumps(obs), services_pb2.Observation))

        sender = threading.Thread(target=observations, daemon=True)
        sender.start()
        lat: dict[str, list[float]] = {"idle": [], "loaded": []}
        size = 0
        for phase in ("idle", "loaded"):
            if phase == "loaded":
                loaded.set()
            for i in pace(CHUNK_DT_S, warmup_n + paced_n):
                reply = stub.GetActions(services_pb2.Empty())
                actions = pickle.loads(reply.data)  # noqa: S301
                t = time.time()
                size = len(reply.data)
                if i >= warmup_n:
                    lat[phase].append((t - actions[0].timestamp) * 1e6)
        stop.set()
        sender.join(5)
        channel.close()
    finally:
        child.stdin.close()
        child.wait(10)
    return {"idle": percentiles(lat["idle"]), "loaded": percentiles(lat["loaded"]), "payload_bytes": size}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short run (about 15 s)")
    p.add_argument("--role", choices=["zenoh-sub", "grpc-server"], help=argparse.SUPPRESS)
    p.add_argument("--expected", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.role == "zenoh-sub":
        zenoh_subscriber(args.expected, timeout_s=600)
        return 0
    if args.role == "grpc-server":
        grpc_server(args.port)
        return 0

    # An isolated loopback rendezvous so a running stack on this machine is not disturbed.
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        os.environ["COMPVLA_ZENOH_PORT"] = str(sock.getsockname()[1])
    paced_n, burst_n, warmup_n, flood_n = (60, 300, 10, 300) if args.quick else (600, 3000, 20, 3000)

    def show(name: str, r: dict) -> None:
        print(f"  {name:<7} p50 {r['p50']:7.0f} us  p99 {r['p99']:7.0f} us  max {r['max']:7.0f} us  (n={r['n']})")

    print(
        f"zenoh + msgpack: {paced_n} chunks at 10 Hz idle, {paced_n} with the 100 Hz state stream, "
        f"then {burst_n} back-to-back ...",
        flush=True,
    )
    z = bench_zenoh(paced_n, burst_n, warmup_n, flood_n)
    for name in ("idle", "loaded", "burst"):
        show(name, z[name])
    print("  the platform's floor: 30 raw bytes on the same link, same pacing (no codec):")
    for name in ("floor-idle", "floor-loaded"):
        show(name.removeprefix("floor-"), z[name])
    print(f"  flood   {z['flood_rate']:.0f} chunks/s sustained ({flood_n} sent unpaced)")
    print("pickle over gRPC (LeRobot AsyncInference.GetActions), same conditions ...", flush=True)
    g = bench_grpc(paced_n, warmup_n)
    for name in ("idle", "loaded"):
        show(name, g[name])
    print(f"  payload per chunk: zenoh {z['payload_bytes']} B, gRPC {g['payload_bytes']} B")
    c = bench_codec(20 if args.quick else 50)
    print(f"decode of one chunk: {c['warm_us']:.0f} us warm, {c['cold']['p50']:.0f} us (p50) after 100 ms asleep")
    r2 = lambda v: round(v, 1)  # noqa: E731
    result = {
        "paced_p50_us": r2(z["loaded"]["p50"]),
        "paced_p99_us": r2(z["loaded"]["p99"]),
        "burst_p50_us": r2(z["burst"]["p50"]),
        "burst_p99_us": r2(z["burst"]["p99"]),
        "flood_chunks_per_s": round(z["flood_rate"]),
        "grpc_paced_p50_us": r2(g["loaded"]["p50"]),
        "grpc_paced_p99_us": r2(g["loaded"]["p99"]),
        "ratio_p99_vs_grpc": round(z["loaded"]["p99"] / g["loaded"]["p99"], 3),
        "idle_paced_p50_us": r2(z["idle"]["p50"]),
        "idle_paced_p99_us": r2(z["idle"]["p99"]),
        "grpc_idle_paced_p50_us": r2(g["idle"]["p50"]),
        "grpc_idle_paced_p99_us": r2(g["idle"]["p99"]),
        "ratio_idle_p99_vs_grpc": round(z["idle"]["p99"] / g["idle"]["p99"], 3),
        "floor_paced_p50_us": r2(z["floor-loaded"]["p50"]),
        "floor_paced_p99_us": r2(z["floor-loaded"]["p99"]),
        "floor_idle_paced_p99_us": r2(z["floor-idle"]["p99"]),
        "paced_p99_over_floor": round(z["loaded"]["p99"] / z["floor-loaded"]["p99"], 3),
        "decode_warm_us": r2(c["warm_us"]),
        "decode_cold_p50_us": r2(c["cold"]["p50"]),
        "zenoh_payload_bytes": z["payload_bytes"],
        "grpc_payload_bytes": g["payload_bytes"],
        "quick": args.quick,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
