"""An .rrd per evaluation episode (`compvla eval --rrd DIR`): the picture `compvla view` draws, from
the evaluation's own loop: states at 100 Hz, every chunk, the reference the controller tracked
(k, d and the virtual target of what the law used, not a re-sampling), the scene and the cameras."""

from __future__ import annotations

from pathlib import Path

import rerun as rr

from .log import ComplianceLog

STATE_EVERY_TICKS = 10  # 100 Hz at 1 kHz, the rate of RobotState
SCENE_EVERY_TICKS = 100


class EpisodeRrd:
    def __init__(self, path: Path, name: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.rec = rr.RecordingStream("compvla", recording_id=name)
        self.rec.save(path)
        self.log = ComplianceLog(self.rec)

    def on_chunk(self, chunk) -> None:
        self.log.chunk_msg(chunk)

    def on_tick(self, env, loop, out) -> None:
        if loop.ticks % STATE_EVERY_TICKS:
            return
        st = env.state()
        self.log.state(st, from_chunk=False)
        ref = out.reference
        if ref is not None:
            self.log.compliance(st.stamp_ns, ref.stiffness, ref.displacement, ref.pose)
        if loop.ticks % SCENE_EVERY_TICKS == 0:
            self.log.scene(env.scene())
        for frame in env.frames_due():
            self.log.camera(frame)

    def close(self, status=None) -> Path:
        if status is not None:
            self.log.task_status(status)
        self.rec.flush()
        self.rec.disconnect()
        return self.path
