"""Camera frames rendered off the physics thread, from snapshots.

The 1 kHz loop only copies MjData when a frame is due (`maybe_snapshot`); a worker thread
renders every camera from that copy with its own renderer (MuJoCo's GL contexts belong to the
thread that made them) and hands each frame to `publish`. A reset builds a new model: the
worker follows it and skips snapshots of the old scene.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Callable

from services.sim.env import SimEnv
from shared.messages import CameraFrame


class FrameRenderer:
    def __init__(self, env: SimEnv, publish: Callable[[CameraFrame], None], name: str = "sim-render") -> None:
        self.env, self.publish = env, publish
        self._request = threading.Event()
        self._stop = threading.Event()
        self._snapshot = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def maybe_snapshot(self) -> None:
        """On the physics thread, after a step: copy the state when the next frame is due."""
        env = self.env
        if env.steps >= env._next_frame_step:
            env._next_frame_step = env.steps + max(1, int(round(1.0 / (env.camera_hz * env.model.opt.timestep))))
            self._snapshot = copy.copy(env.data)  # MjData copies deeply; the worker owns the copy
            self._request.set()

    def _run(self) -> None:
        view: SimEnv | None = None
        try:
            while not self._stop.is_set():
                if not self._request.wait(0.1):
                    continue
                self._request.clear()
                data = self._snapshot
                if data is None:
                    continue
                if view is None or view.model is not self.env.model:
                    # Shares the model; the renderer is this thread's, kept across resets.
                    renderer = view._renderer if view is not None else None
                    view = copy.copy(self.env)
                    view._renderer = renderer
                if data.qpos.shape[0] != view.model.nq:
                    continue  # a snapshot of the scene before a reset
                view.data = data
                for cam in self.env.cameras:
                    self.publish(view.render(cam))
        finally:
            if view is not None:
                view.close()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
