"""The training loss curve of a run: `RUN/loss.csv` as lerobot-train logs, and `RUN/loss.png`.

`compvla-policy train` records each of lerobot-train's log lines (its MetricsTracker: the step,
the epoch and the losses averaged since the last line) into `RUN/loss.csv` while it trains, a
resumed run appending, and draws `RUN/loss.png` when it ends. `compvla-policy loss-curve RUN`
draws it again; `--log FILE` rebuilds the rows from a saved lerobot-train log instead (a run
trained without the recorder).
"""

from __future__ import annotations

import csv
import logging
import re
from pathlib import Path

CSV_NAME, PNG_NAME = "loss.csv", "loss.png"
# The columns: lerobot's tracker keys, the losses as the CompVLA / pi0 models report them.
COLUMNS = ("step", "epoch", "loss", "loss_action", "loss_joints_aux", "loss_compliance", "lr")


class LossCurveError(ValueError):
    """A run or log without loss rows to draw."""


class LossRecorder(logging.Filter):
    """Appends a row to `path` for each log record whose message is lerobot's MetricsTracker
    (`logging.info(train_tracker)` in lerobot-train); every record passes on unchanged.

    A filter on the root logger, not a handler: lerobot-train's `init_logging` clears the root
    logger's handlers when it starts, and its tracker lines are logged on the root logger."""

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = Path(path)
        self._warned = False

    def filter(self, record: logging.LogRecord) -> bool:
        to_dict = getattr(record.msg, "to_dict", None)
        if to_dict is not None:
            self._record(to_dict)
        return True

    def _record(self, to_dict) -> None:
        try:
            values = to_dict()
            row = {"step": int(values["steps"]), "epoch": float(values["epochs"])}
        except (KeyError, TypeError, ValueError) as exc:
            if not self._warned:  # lerobot's tracker changed its keys: say so once, keep training
                self._warned = True
                logging.getLogger(__name__).warning("loss curve: a tracker line without steps/epochs (%s)", exc)
            return
        row.update({k: float(values[k]) for k in COLUMNS[2:] if k in values})
        try:
            # lerobot-train refuses to start in a run directory that exists and may not have
            # made it yet at its first log line: made here, no earlier.
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.exists()
            with self.path.open("a", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS)
                if new:
                    w.writeheader()
                w.writerow(row)
        except OSError as exc:  # a full disk costs the curve, not the training
            logging.getLogger(__name__).warning("loss curve: cannot write %s: %s", self.path, exc)


def read_rows(path: str | Path) -> list[dict[str, float]]:
    """The rows of a loss.csv, one per step (a resumed run's repeat of a step: the later row)."""
    path = Path(path)
    if not path.is_file():
        raise LossCurveError(f"{path}: no such file (train with compvla-policy train, or pass --log)")
    by_step: dict[int, dict[str, float]] = {}
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            try:
                row = {k: float(v) for k, v in r.items() if k in COLUMNS and v not in ("", None)}
            except ValueError:  # a line cut short by a killed run: the others still draw
                continue
            if "step" in row and "loss" in row:
                by_step[int(row["step"])] = row
    return [by_step[s] for s in sorted(by_step)]


_TRACKER = re.compile(r"step:(\d+(?:\.\d+)?)([KMB]?) .*?epch:([\d.]+) (.*)")
_METRIC = re.compile(r"(\w+):(-?[\d.]+(?:e[-+]?\d+)?)")


def rows_from_log(text: str) -> list[dict[str, float]]:
    """Rows from lerobot-train's own log lines (`step:1K smpl:... epch:0.41 loss:6.012 ...`). It
    prints the step abbreviated from 1000 on; lines come every `log_freq` steps, so an
    abbreviated step is the previous one plus the interval of the first two exact ones."""
    rows: list[dict[str, float]] = []
    interval = None
    for line in text.replace("\r", "\n").splitlines():
        m = _TRACKER.search(line)
        if m is None:
            continue
        number, suffix, epoch, rest = m.groups()
        if suffix:
            if not rows or interval is None:
                raise LossCurveError("the log's first two tracker lines must give their steps exactly (below 1000)")
            step = int(rows[-1]["step"]) + interval
        else:
            step = int(float(number))
            if rows and interval is None:
                interval = step - int(rows[-1]["step"])
        row = {"step": float(step), "epoch": float(epoch)}
        row.update({k: float(v) for k, v in _METRIC.findall(rest) if k in COLUMNS})
        if "loss" in row:
            rows.append(row)
    return rows


def plot(rows: list[dict[str, float]], out: str | Path, title: str = "") -> Path:
    """Draw the total loss and its parts against the step into `out` (PNG, log scale)."""
    if not rows:
        raise LossCurveError("no loss rows to draw")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, style in (("loss", "-"), ("loss_action", "--"), ("loss_joints_aux", ":"), ("loss_compliance", "-.")):
        if all(key in r for r in rows):
            ax.plot(steps, [r[key] for r in rows], style, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss (mean since the line before)")
    ax.set_title(title or f"loss {rows[0]['loss']:.2f} -> {rows[-1]['loss']:.2f} over {int(steps[-1])} steps")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def draw_run(run: str | Path, log: str | Path | None = None, out: str | Path | None = None) -> Path:
    """RUN/loss.png from RUN/loss.csv, or from the lerobot-train log `log`."""
    run = Path(run)
    if log is not None:
        try:
            rows = rows_from_log(Path(log).read_text(errors="replace"))
        except OSError as exc:
            raise LossCurveError(f"--log {log}: {exc.strerror or exc}") from None
        if not rows:
            raise LossCurveError(f"--log {log}: no lerobot-train tracker lines (step:... loss:...)")
    else:
        rows = read_rows(run / CSV_NAME)
    return plot(rows, out or run / PNG_NAME)
