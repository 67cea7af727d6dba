"""Chunk queries that read only the queried column: lerobot's own fix, for the lerobot we pin.

A policy that predicts chunks asks the dataset for the next 25 actions of every frame it
samples (`delta_timestamps`). lerobot 0.6.1 answers with `hf_dataset[key][rows]`, and because
lerobot sets a custom transform on the dataset, `datasets` (>= 4.4) fetches and converts the
*whole* rows: on a dataset with image columns (`compvla-recorder convert --images`, what
training uses) every sample decodes 25 frames x every camera only to throw them away. On two
CPU cores that is about 0.5 s of data loading per batch of 16, which the loader's worker
takes from the trainer (huggingface/lerobot#2895, #4392; fixed upstream after 0.6.1 with
single-column views).

`install()` gives `DatasetReader` that fix: the query goes through a cached
`select_columns(key)` view of the same dataset, which keeps lerobot's column-wise transform, so
the tensors are the same and only the current frame's images are decoded. It does nothing on a
lerobot that has the fix (its reader has `_column_view`). `compvla-policy train` installs it
before lerobot-train builds the dataset; the loader's workers are forked and inherit it.
"""

from __future__ import annotations

import torch

_VIEWS = "_compvla_column_views"


def _query_columns(self, query_indices: dict[str, list[int]]) -> dict:
    """`DatasetReader._query_hf_dataset` through one single-column view per key."""
    views = self.__dict__.setdefault(_VIEWS, {})
    result: dict = {}
    for key, rows in query_indices.items():
        if key in self._meta.video_keys:
            continue  # decoded from the video files, not the table
        if self._absolute_to_relative_idx is not None:
            rows = [self._absolute_to_relative_idx[i] for i in rows]
        source, view = views.get(key, (None, None))
        if source is not self.hf_dataset:  # first query, or the table was reloaded
            view = self.hf_dataset.select_columns(key)
            views[key] = (self.hf_dataset, view)
        result[key] = torch.stack(view[rows][key])
    return result


def install() -> bool:
    """Route lerobot's chunk queries through single-column views; True when it did."""
    from lerobot.datasets import dataset_reader

    reader = dataset_reader.DatasetReader
    if hasattr(reader, "_column_view"):  # this lerobot queries columns itself
        return False
    reader._query_hf_dataset = _query_columns
    return True
