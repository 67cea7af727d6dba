"""compvla-policy average: one checkpoint whose weights are the mean of several of one run's.

    compvla-policy average RUN/checkpoints/004500 RUN/checkpoints/005000 ... --out DIR

Averaging the weights a run passed through late in its schedule (stochastic weight averaging,
Izmailov et al. 2018) evens out the step-to-step wander of the last checkpoints, which at this
project's small scale trade one task against another. Each input is a lerobot checkpoint
(`RUN/checkpoints/STEP`) or its `pretrained_model` directory; they must be the same model: the
same config, the same tensors by name and shape, and the same normalisation statistics (one
dataset). Float tensors are averaged in float64 and stored in their own dtype; any other
tensor must be equal in every input. DIR gets the last input's config and processors, the
averaged `model.safetensors`, and `averaged_from.json` naming the inputs, so `compvla eval
--policy compvla:DIR` (or `pi0:DIR`) serves it like any checkpoint.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

MODEL = "model.safetensors"
PROVENANCE = "averaged_from.json"
# What a served checkpoint needs besides the weights (model_backend checks the same names).
REQUIRED = ("config.json", MODEL, "policy_preprocessor.json", "policy_postprocessor.json")


class AverageError(ValueError):
    """Inputs that cannot be averaged into one checkpoint; the message names the input and why."""


def model_dir(path: str | Path) -> Path:
    """The `pretrained_model` directory of a lerobot checkpoint, or `path` itself when it is one."""
    root = Path(path)
    if (root / "pretrained_model" / MODEL).is_file():
        root = root / "pretrained_model"
    missing = [name for name in REQUIRED if not (root / name).is_file()]
    if missing:
        raise AverageError(
            f"{path}: not a checkpoint (no {', '.join(missing)}); expected RUN/checkpoints/STEP or its pretrained_model"
        )
    return root


def _config(root: Path) -> dict:
    config = json.loads((root / "config.json").read_text())
    config.pop("device", None)  # where it ran, not what it is
    return config


def _stats(root: Path) -> dict:
    """The processors' saved tensors (the normalisation statistics), keyed `file:name`."""
    from safetensors.torch import load_file

    files = sorted(root.glob("policy_*processor*.safetensors"))
    return {f"{f.name}:{name}": t for f in files for name, t in load_file(f).items()}


def _same_tensors(a: dict, b: dict) -> bool:
    import torch

    return a.keys() == b.keys() and all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)


def average(inputs: list[str | Path], out: str | Path) -> Path:
    """Write the mean of `inputs`' weights as a checkpoint at `out` (which must not exist yet)."""
    import torch
    from safetensors.torch import load_file, save_file

    if len(inputs) < 2:
        raise AverageError(f"give two or more checkpoints to average (got {len(inputs)})")
    out = Path(out)
    if out.exists():
        raise AverageError(f"--out {out} exists; averaging writes a new checkpoint directory")
    roots = [model_dir(p) for p in inputs]
    if len(set(r.resolve() for r in roots)) < len(roots):
        raise AverageError("a checkpoint is given twice")
    first, config, stats = roots[0], _config(roots[0]), _stats(roots[0])
    sums: dict[str, torch.Tensor] = {}
    kept: dict[str, torch.Tensor] = {}
    for root in roots:
        if _config(root) != config:
            raise AverageError(f"{root}: its config.json differs from {first}'s: not the same model")
        if not _same_tensors(_stats(root), stats):
            raise AverageError(f"{root}: its normalisation statistics differ from {first}'s: not the same dataset")
        weights = load_file(root / MODEL)
        if sums or kept:
            names = set(sums) | set(kept)
            if weights.keys() != names:
                diff = sorted(names.symmetric_difference(weights))[:3]
                raise AverageError(f"{root}: its tensors differ from {first}'s by name ({', '.join(diff)} ...)")
        for name, tensor in weights.items():
            if tensor.is_floating_point():
                if name in sums and sums[name].shape != tensor.shape:
                    raise AverageError(
                        f"{root}: tensor {name} has shape {tuple(tensor.shape)}, {first} has {tuple(sums[name].shape)}"
                    )
                sums[name] = sums[name] + tensor.double() if name in sums else tensor.double()
            elif name not in kept:
                kept[name] = tensor
            elif not torch.equal(kept[name], tensor):
                raise AverageError(f"{root}: tensor {name} ({tensor.dtype}) is not a float and differs from {first}'s")
    dtypes = {name: t.dtype for name, t in load_file(roots[-1] / MODEL).items()}
    mean = {name: (s / len(roots)).to(dtypes[name]).contiguous() for name, s in sums.items()}
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    # The last input's config and processors; the weights replaced; then renamed into place, so
    # an interrupted run leaves no half-written checkpoint at `out`.
    shutil.copytree(roots[-1], tmp)
    save_file({**mean, **kept}, tmp / MODEL)
    provenance = {"method": "uniform mean of the weights", "inputs": [str(r.resolve()) for r in roots]}
    (tmp / PROVENANCE).write_text(json.dumps(provenance, indent=1) + "\n")
    tmp.rename(out)
    return out


def add_average_arguments(p) -> None:
    p.add_argument(
        "checkpoints", nargs="+", metavar="CHECKPOINT", help="RUN/checkpoints/STEP (or its pretrained_model)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="the averaged checkpoint's directory (must not exist)")
