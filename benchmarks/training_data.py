"""Training data loading: one sample with its 25-action chunk, lerobot 0.6.1's query against ours.

    python benchmarks/training_data.py [--dataset DIR] [--samples 200]

A sample of a chunk-predicting policy is its frame (state, camera images) plus the next 25
actions (`delta_timestamps`, what lerobot-train asks of the dataset for CompVLA). lerobot 0.6.1
fetches those 25 rows whole and converts every column, decoding each camera's frame of every row;
`services.policy.dataset_queries` (what `compvla-policy train` installs) reads the action column
alone. Both are timed on the same dataset in alternating rounds over the same random frames.
`--dataset`: a dataset of `compvla-recorder convert --images` (PNG frames, the training format);
without it a synthetic one in the same layout is written to a temporary directory (two 64x64
cameras, the small preset's, 4 episodes of 100 frames). The last line printed is a JSON object.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # policy_dataset_support: the synthetic dataset


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", type=Path, default=None, help="a converted dataset with PNG frames")
    p.add_argument("--samples", type=int, default=200, help="samples per query form and round (default 200)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    args = p.parse_args(argv)

    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from services.policy import dataset_queries
    from shared.dataset import FPS
    from shared.messages import CHUNK_HORIZON

    with tempfile.TemporaryDirectory() as tmp:
        root = args.dataset
        if root is None:
            from policy_dataset_support import write_dataset

            root = write_dataset(Path(tmp) / "ds", episodes=4, length=100, cameras=("front", "wrist"), size=64,
                                 use_videos=False)  # fmt: skip
        if not (root / "meta" / "info.json").is_file():
            print(f"training_data: {root} is not a LeRobot dataset (no meta/info.json)", file=sys.stderr)
            return 2
        chunk = {"action": [i / FPS for i in range(CHUNK_HORIZON)]}
        ds = LeRobotDataset("local/bench", root=root, delta_timestamps=chunk)
        rng = random.Random(0)
        frames = [rng.randrange(len(ds)) for _ in range(args.samples)]
        reader = dataset_reader.DatasetReader
        forms = {"rows": reader._query_hf_dataset, "column": dataset_queries._query_columns}
        times: dict[str, list[float]] = {name: [] for name in forms}
        for _ in range(args.rounds):
            for name, query in forms.items():
                reader._query_hf_dataset = query
                ds[frames[0]]  # the view is built once
                for i in frames:
                    start = time.perf_counter()
                    ds[i]
                    times[name].append(time.perf_counter() - start)
        reader._query_hf_dataset = forms["rows"]
        cams = len(ds.meta.camera_keys)
        out = {
            "frames": len(ds),
            "cameras": cams,
            "chunk": CHUNK_HORIZON,
            "sample_rows_p50_ms": round(1e3 * statistics.median(times["rows"]), 2),
            "sample_column_p50_ms": round(1e3 * statistics.median(times["column"]), 2),
        }
        out["speedup"] = round(out["sample_rows_p50_ms"] / out["sample_column_p50_ms"], 1)
        out["batch16_rows_ms"] = round(16 * out["sample_rows_p50_ms"], 1)
        out["batch16_column_ms"] = round(16 * out["sample_column_p50_ms"], 1)
    print(f"a sample with its {CHUNK_HORIZON}-action chunk, {cams} cameras: lerobot 0.6.1's row query "
          f"{out['sample_rows_p50_ms']} ms, the column query {out['sample_column_p50_ms']} ms "
          f"({out['speedup']}x); a batch of 16: {out['batch16_rows_ms']} / {out['batch16_column_ms']} ms")  # fmt: skip
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
