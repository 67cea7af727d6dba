"""Raw capture of every stream of an episode from zenoh into one MCAP file.

Payloads are stored as they travelled (compvla msgpack, `shared.codec`), one MCAP channel per
key, log time = arrival, publish time = the message's own stamp when it has one. Each rate is
kept as published: nothing is resampled here (that is the converter's job).

Crash safety: an open episode is written to `<name>.mcap.partial`, and every `flush_s` the
chunk in progress is closed, written and fsynced, so a killed recorder loses at most the
last `flush_s` of it. A finished episode gets its metadata and summary, is fsynced, and only
then renamed to `<name>.mcap`: a `.mcap` file is always complete. `repair()` turns partial
files into valid episodes (marked `interrupted`) or discards those with nothing readable.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh
from mcap.exceptions import McapError
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from shared.codec import CodecError, decode, envelope_header
from shared.keys import Keys
from shared.messages import TaskCommand, TaskStatus

log = logging.getLogger("compvla.recorder")
ENCODING = "compvla-msgpack"
PARTIAL = ".mcap.partial"
_SAFE_NAME = re.compile(r"[^A-Za-z0-9_.-]+")


def episode_name(task_id: str = "", task: str = "") -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    base = "_".join(p for p in (stamp, task, task_id) if p)
    return _SAFE_NAME.sub("-", base)


def episode_suffix(task_id: str, task: str) -> str:
    """What every `episode_name(task_id, task)` ends with, whenever it was made."""
    return _SAFE_NAME.sub("-", "_" + "_".join(p for p in (task, task_id) if p))


def start_metadata(cmd: TaskCommand) -> dict[str, str]:
    """The first metadata of the episode a TaskCommand 'start' opens."""
    meta = {"task": cmd.task, "instruction": cmd.instruction, "task_id": cmd.task_id}
    if cmd.seed is not None:
        meta["seed"] = str(cmd.seed)
    return meta


def outcome_metadata(status: TaskStatus | None) -> dict[str, str]:
    """An episode's outcome from the last TaskStatus recorded in it."""
    st = status
    return {
        "outcome": st.state if st else "unknown",
        "metric": f"{st.metric:.4f}" if st else "",
        "reason": st.reason if st else "",
        **({"task": st.task, "instruction": st.instruction} if st and st.task else {}),
    }


class EpisodeWriter:
    """One MCAP file being written; `finish` makes it final, atomically."""

    def __init__(self, directory: Path, name: str, metadata: dict[str, str]) -> None:
        self.final_path = directory / f"{name}.mcap"
        if self.final_path.exists():
            raise FileExistsError(f"episode {self.final_path} exists already")
        self.path = directory / f"{name}{PARTIAL}"
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in finish/abort)
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=8 << 20)
        self._writer.start(profile="compvla", library="compvla-recorder")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.metadata = dict(metadata)
        self.messages = 0
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        # Written first, so that even a file cut short says which episode it was.
        self._writer.add_metadata("episode_start", self.metadata)

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        try:
            type_name, stamp = envelope_header(payload)
        except CodecError:
            type_name, stamp = "unknown", None
        channel = self._channels.get(key)
        if channel is None:
            schema = self._schemas.get(type_name)
            if schema is None:
                schema = self._writer.register_schema(name=type_name, encoding=ENCODING, data=b"")
                self._schemas[type_name] = schema
            channel = self._writer.register_channel(topic=key, message_encoding=ENCODING, schema_id=schema)
            self._channels[key] = channel
        publish = stamp if isinstance(stamp, int) and stamp >= 0 else log_time_ns
        self._writer.add_message(
            channel, log_time=log_time_ns, data=payload, publish_time=publish, sequence=self.messages
        )
        self.messages += 1
        self.first_ns = self.first_ns if self.first_ns is not None else log_time_ns
        self.last_ns = log_time_ns

    def flush(self) -> None:
        self._writer.flush()
        os.fsync(self._file.fileno())

    def finish(self, outcome: dict[str, str]) -> Path:
        meta = {
            **self.metadata,
            **outcome,
            "messages": str(self.messages),
            "duration_s": f"{((self.last_ns or 0) - (self.first_ns or 0)) / 1e9:.3f}",
        }
        self._writer.add_metadata("episode", meta)
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        os.replace(self.path, self.final_path)
        _fsync_dir(self.final_path.parent)
        return self.final_path

    def abort(self) -> None:
        """Close the file unfinished: it stays `.mcap.partial`, for `repair` or to be recorded again."""
        try:
            self.flush()
        except (OSError, ValueError):
            pass
        self._file.close()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class RepairResult:
    path: Path
    action: str  # "repaired" | "discarded"
    messages: int
    detail: str = ""


def repair(directory: Path) -> list[RepairResult]:
    """Turn every partial episode into a valid one with what it holds, or discard it."""
    results = []
    for partial in sorted(directory.glob(f"*{PARTIAL}")):
        name = partial.name[: -len(PARTIAL)]
        schemas, channels, messages, metadata, error = {}, {}, [], {}, ""
        try:
            with open(partial, "rb") as f:
                for record in StreamReader(f).records:
                    kind = type(record).__name__
                    if kind == "Schema":
                        schemas[record.id] = record
                    elif kind == "Channel":
                        channels[record.id] = record
                    elif kind == "Message":
                        messages.append(record)
                    elif kind == "Metadata" and record.name == "episode_start":
                        metadata = dict(record.metadata)
        except (McapError, EOFError, ValueError, OSError) as exc:  # the cut-off end of the file
            error = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # a damaged chunk can fail inside decompression too
            error = f"{type(exc).__name__}: {exc}"
        if not messages:
            partial.unlink()
            results.append(RepairResult(partial, "discarded", 0, error or "no messages"))
            log.warning("discarded partial episode", extra={"path": str(partial), "reason": error or "empty"})
            continue
        results.append(_rewrite(partial, directory, name, schemas, channels, messages, metadata, error))
    return results


def _rewrite(partial, directory, name, schemas, channels, messages, metadata, error) -> RepairResult:
    tmp = directory / f"{name}.mcap.repairing"
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="compvla", library="compvla-recorder")
        schema_ids = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in schemas.items()}
        channel_ids = {
            cid: w.register_channel(c.topic, c.message_encoding, schema_ids.get(c.schema_id, 0))
            for cid, c in channels.items()
        }
        for m in messages:
            if m.channel_id in channel_ids:
                w.add_message(channel_ids[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        duration = (messages[-1].log_time - messages[0].log_time) / 1e9
        w.add_metadata(
            "episode",
            {
                **metadata,
                "outcome": "interrupted",
                "repaired": "true",
                "messages": str(len(messages)),
                "duration_s": f"{duration:.3f}",
            },
        )
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    final = directory / f"{name}.mcap"
    os.replace(tmp, final)
    partial.unlink()
    log.warning("repaired partial episode", extra={"path": str(final), "messages": len(messages)})
    return RepairResult(final, "repaired", len(messages), error)


@dataclass
class RecorderStats:
    received: int = 0
    written: int = 0
    dropped: int = 0
    episodes: list[str] = field(default_factory=list)


class Recorder:
    """Subscribes to everything under the prefix; writes episodes as task commands or the CLI say."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, out: Path, flush_s: float = 0.5, queue_size: int = 20000
    ) -> None:
        self.session, self.keys, self.out = session, keys, out
        out.mkdir(parents=True, exist_ok=True)
        self.flush_s = flush_s
        self.stats = RecorderStats()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._episode: EpisodeWriter | None = None
        self._last_status: TaskStatus | None = None
        self._control: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._sub = session.declare_subscriber(keys.everything, self._on_sample)

    # zenoh's thread: enqueue only (a slow callback stalls every subscription of the session).
    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.stats.received += 1
        try:
            self._queue.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))
        except queue.Full:
            self.stats.dropped += 1

    def start(self) -> None:
        self._thread.start()

    def begin(self, name: str, metadata: dict[str, str] | None = None) -> None:
        self._control.put(("begin", name, metadata or {}))

    def end(self, outcome: dict[str, str] | None = None) -> None:
        self._control.put(("end", outcome or {}, None))

    @property
    def recording(self) -> bool:
        return self._episode is not None

    def _handle_control(self) -> None:
        while True:
            try:
                op, a, b = self._control.get_nowait()
            except queue.Empty:
                return
            if op == "begin":
                if self._episode is not None:
                    self._finish({"outcome": "superseded"})
                self._episode = EpisodeWriter(self.out, a, {"name": a, "prefix": self.keys.prefix, **b})
                self._last_status = None
                log.info("episode started", extra={"path": str(self._episode.path)})
            elif op == "end" and self._episode is not None:
                self._finish(a)

    def _finish(self, outcome: dict[str, str]) -> None:
        result = {**outcome_metadata(self._last_status), **outcome}
        path = self._episode.finish(result)
        self.stats.episodes.append(str(path))
        log.info(
            "episode finished",
            extra={"path": str(path), "messages": self._episode.messages, "outcome": result["outcome"]},
        )
        self._episode = None

    def _watch_task(self, key: str, payload: bytes) -> None:
        """Task commands start and stop episodes; task status gives their outcome."""
        if key == self.keys.task_command:
            try:
                cmd = decode(payload, TaskCommand)
            except CodecError:
                return
            if cmd.command == "start":
                self.begin(episode_name(cmd.task_id, cmd.task), start_metadata(cmd))
            elif cmd.command == "stop":
                self.end()
        elif key == self.keys.task_status and self._episode is not None:
            try:
                self._last_status = decode(payload, TaskStatus)
            except CodecError:
                pass

    def _run(self) -> None:
        next_flush = time.monotonic() + self.flush_s
        while not (self._stop.is_set() and self._queue.empty()):
            self._handle_control()
            try:
                key, payload, t = self._queue.get(timeout=0.05)
            except queue.Empty:
                key = None
            if key is not None:
                if key in (self.keys.task_command, self.keys.task_status):
                    self._watch_task(key, payload)
                    self._handle_control()
                if self._episode is not None:
                    self._episode.write(key, payload, t)
                    self.stats.written += 1
            if self._episode is not None and time.monotonic() >= next_flush:
                self._episode.flush()
                next_flush = time.monotonic() + self.flush_s
        self._handle_control()
        if self._episode is not None:
            self._finish({"outcome": "stopped"})

    def close(self) -> None:
        """Stop receiving, write what is queued, finish an open episode."""
        try:
            self._sub.undeclare()
        except Exception:
            pass
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(30)
