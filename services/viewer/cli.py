"""`compvla view`: see what the robot yields, in rerun: cameras, the TCP path, the chunk's reference,
the virtual target, the stiffness ellipsoid, the wrench, and k, d, force (and the energy tank) over time.

    compvla view                              live from zenoh (spawns the rerun viewer)
    compvla view --web                        live, served as rerun's web viewer (http://127.0.0.1:9090)
    compvla view --mcap EPISODE.mcap          a recorded episode (compvla-recorder)
    compvla view --dataset DIR --episode 3    a converted demonstration with its k, d labels
    ... --save FILE.rrd                       write the recording instead (headless machines, tests)
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path

from shared.logs import refuse
from shared.session import add_zenoh_arguments, session_scope

APP_ID = "compvla"


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group()
    src.add_argument("--mcap", type=Path, metavar="FILE", help="a recorded episode (compvla-recorder's .mcap)")
    src.add_argument("--dataset", type=Path, metavar="DIR", help="a converted LeRobot dataset (with --episode)")
    p.add_argument("--episode", type=int, default=0, help="--dataset: the episode index (default 0)")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--save", type=Path, metavar="FILE", help="write an .rrd file instead of spawning a viewer")
    out.add_argument("--web", action="store_true", help="serve rerun's web viewer instead of spawning the native one")
    p.add_argument("--web-port", type=int, default=9090, help="--web: the HTTP port of the web viewer")
    p.add_argument("--grpc-port", type=int, default=9876, help="--web: the port the viewer reads the data from")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="live: stop after S seconds")
    add_zenoh_arguments(p)


def run_view(args: argparse.Namespace, stop: threading.Event) -> int:
    try:
        import rerun as rr
    except ImportError:
        print("compvla view: needs rerun-sdk (pip install 'compvla[viewer]')", file=sys.stderr)
        return 2
    from services.viewer.log import ComplianceLog
    from services.viewer.sources import Live, ViewError, from_dataset, from_mcap

    if args.save is not None and args.mcap is None and args.dataset is None and args.duration is None:
        print("compvla view: --save of a live view needs --duration S (or Ctrl-C ends it)", file=sys.stderr)
    name = args.mcap.stem if args.mcap else f"{args.dataset.name}-episode-{args.episode}" if args.dataset else "live"
    rec = rr.RecordingStream(APP_ID, recording_id=name)
    if args.save is not None:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(args.save)
    elif args.web:
        url = rec.serve_grpc(grpc_port=args.grpc_port)
        rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=url)
        print(f"compvla view: web viewer at http://127.0.0.1:{args.web_port} (data: {url}); Ctrl-C stops", flush=True)
    elif sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        print("compvla view: no display for rerun's native viewer: use --save FILE.rrd or --web", file=sys.stderr)
        return 2
    else:
        # The native viewer is the `rerun` executable of the rerun-sdk wheel, beside this Python
        # (found even when the virtual environment is not activated).
        os.environ["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])
        try:
            rec.spawn()
        except Exception as exc:  # no viewer executable, or it cannot start (no display)
            print(
                f"compvla view: cannot start rerun's viewer ({type(exc).__name__}: {str(exc).splitlines()[0]}); "
                "use --save FILE.rrd or --web on a machine without a display",
                file=sys.stderr,
            )
            return 2
    log = ComplianceLog(rec)
    try:
        if args.mcap is not None:
            summary = from_mcap(args.mcap, log)
        elif args.dataset is not None:
            summary = from_dataset(args.dataset, args.episode, log)
        else:
            from shared.session import settings_from_args

            settings = settings_from_args(args)
            with session_scope(settings) as session:
                live = Live(session, settings.keys, log)
                print(f"compvla view: live from {settings.keys.prefix}; Ctrl-C stops", flush=True)
                try:
                    summary = live.run(stop, args.duration)
                finally:
                    live.close()
    except ViewError as exc:
        return refuse("compvla view", exc)
    try:
        rec.flush()
    except RuntimeError as exc:  # the viewer went away (closed, or never came up)
        print(f"compvla view: the viewer did not take the recording: {exc}", file=sys.stderr)
        return 1
    if args.web and (args.mcap is not None or args.dataset is not None):
        print("compvla view: serving the recording; Ctrl-C stops", flush=True)
        stop.wait()
    parts = ", ".join(f"{n} {k}" for k, n in sorted(summary.items()))
    print(f"compvla view: {parts or 'nothing'}" + (f" -> {args.save}" if args.save else ""), flush=True)
    return 0
