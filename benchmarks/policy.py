"""Inference latency of CompVLA against pi0 of the same sizes, and pi0's prefix alone.

    python benchmarks/policy.py [--quick] [--preset tiny|small|paper] [--iters N] [--device cuda|cpu]
    python benchmarks/policy.py --train-step [--preset small] [--batch-size 16]

Per iteration, interleaved (batch size 1, random weights, a normalised batch: images of the
preset's resolution and cameras, a 13-value state, language tokens of the preset's length):

- `compvla`: `CompVLAPolicy.predict_action_chunk`: the prefix KV cache once, 10 Euler steps of
  the action expert, the twists integrated into the reference poses (the condition), 10 steps
  of the compliance expert against the same cache;
- `pi0`: the pi0 baseline that `compvla-policy serve --policy pi0:DIR` serves
  (`CompVLAConfig(variant="pi0")`: the same backbone without the compliance expert), holding
  the CompVLA's own weights (every one of its tensors loaded from it), timed through its
  `predict_action_chunk`: image preparation, the prefix KV cache and 10 Euler steps of the
  action expert (`CompVLAFlowMatching.sample_actions`, the method CompVLA runs before its
  compliance expert) -- what lerobot's `PI0Pytorch.sample_actions` computes (pi0's embedding
  code, pi0's modules of the same variants, the same attention implementation). lerobot's
  PI0Policy itself is not built: it fixes SigLIP so400m and a 257k vocabulary, so it cannot be
  built at tiny sizes, and one code path for both presets keeps the comparison exact (`pi0_impl`
  in the JSON says so);
- `pi0_prefix`: image preparation + images and language through the VLM, building the cache.

`extra_over_expert` = (CompVLA - pi0) / (pi0 - prefix) on the p50s: CompVLA's extra time over
the time pi0 spends in its expert; with the prefix shared it should be about 1 (the compliance
expert has the action expert's size and step count), the issue's bound is 1.15.
The last line printed is one JSON object. `--preset paper` (bfloat16, three cameras, 224x224)
needs a CUDA GPU; without one it builds the model on the meta device and exits with an error,
unless `--device cpu` asks for it: then it builds CompVLA for real (float32 while building,
then bfloat16: about 19 GB at the peak) and runs one chunk on the CPU, a check that the paper
preset runs end to end, not a figure.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from shared.dataset import STATE_KEY, camera_of  # noqa: E402


def percentile_ms(samples: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(samples) * 1e3, q))


def build(preset: str, device: str, variant: str = "compvla"):
    import torch

    from services.policy.compvla import CompVLAConfig, CompVLAPolicy

    cfg = CompVLAConfig(preset=preset, device=device, variant=variant).default_features()
    torch.manual_seed(0)
    with torch.device(device):
        policy = CompVLAPolicy(cfg)
    return policy.to(device).eval()


def pi0_baseline_of(policy, preset: str, device: str):
    """The pi0 baseline of `policy`'s sizes holding `policy`'s weights: all of its own tensors are
    loaded, the compliance expert and projections are what is left over."""
    pi0 = build(preset, device, variant="pi0")
    result = pi0.load_state_dict(policy.state_dict(), strict=False)
    extra = [k for k in result.unexpected_keys if "compliance" not in k]
    if result.missing_keys or extra:
        raise RuntimeError(f"pi0 baseline is not CompVLA minus its compliance expert: {result}")
    return pi0.eval()


def make_batch(cfg, device: str, size: int = 1) -> dict:
    import torch

    g = torch.Generator().manual_seed(0)
    h, w = cfg.image_resolution
    batch = {
        key: torch.rand(size, 3, h, w, generator=g).to(device)
        for key, feat in cfg.input_features.items()
        if camera_of(key) is not None
    }
    state = np.concatenate([np.diag([1.0, -1.0, -1.0]).reshape(9), [0.4, 0.0, 0.3], [0.04]])
    batch[STATE_KEY] = torch.tensor(state, dtype=torch.float32)[None].repeat(size, 1).to(device)
    n = cfg.tokenizer_max_length
    valid = min(n, 10)  # an instruction of ~10 tokens, right-padded like the tokenizer step
    tokens = torch.zeros(size, n, dtype=torch.long)
    tokens[:, :valid] = torch.randint(4, cfg.vocab_size, (valid,), generator=g)
    mask = torch.zeros(size, n, dtype=torch.bool)
    mask[:, :valid] = True
    batch["observation.language.tokens"] = tokens.to(device)
    batch["observation.language.attention_mask"] = mask.to(device)
    return batch


def measure_train_step(preset: str, device: str, batch_size: int, iters: int) -> int:
    """One training step (forward, both losses, backward, AdamW) of `preset` at `batch_size`, timed
    interleaved with its peers in the same run: the tiny preset, `preset` with three cameras
    at 96x96 in 12x12 patches (the same 64 tokens a camera: what a third camera and larger images
    cost), and `preset` with the joint forward's attention in transformers' eager form (what the
    fused kernel saves). Random weights and data: the model's cost, not lerobot's data loading
    (video decoding comes on top in lerobot-train)."""
    import torch
    from transformers.models.gemma import modeling_gemma

    from services.policy.compvla import CompVLAConfig, CompVLAPolicy, modeling_compvla

    fused = modeling_compvla.joint_attention

    def eager(attn, query, key, value, mask_4d):
        return modeling_gemma.eager_attention_forward(attn, query, key, value, mask_4d, attn.scaling)[0]

    wide = {"image_resolution": (96, 96), "num_cameras": 3, "vision_patch_size": 12}
    variants = [(preset, preset, {}), (f"{preset}@eager", preset, {}), (f"{preset}@96x96x3", preset, wide)]
    if preset != "tiny":
        variants.insert(1, ("tiny", "tiny", {}))
    attention = {name: eager if name.endswith("@eager") else fused for name, _, _ in variants}
    runs = {}
    for name, base, overrides in variants:
        cfg = CompVLAConfig(preset=base, device=device, **overrides).default_features()
        torch.manual_seed(0)
        policy = CompVLAPolicy(cfg).to(device).train()
        batch = make_batch(cfg, device, batch_size)
        g = torch.Generator().manual_seed(1)
        batch["action"] = 0.3 * torch.randn(batch_size, cfg.chunk_size, cfg.action_dim, generator=g).to(device)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
        runs[name] = (policy, batch, opt, sum(p.numel() for p in policy.parameters()))
    times: dict[str, list[float]] = {k: [] for k in runs}
    for i in range(2 + iters):
        for name, (policy, batch, opt, _) in runs.items():
            modeling_compvla.joint_attention = attention[name]
            start = time.perf_counter()
            loss, _ = policy.forward(batch)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            if i >= 2:
                times[name].append(time.perf_counter() - start)
    modeling_compvla.joint_attention = fused
    result = {"preset": preset, "device": device, "batch_size": batch_size, "iters": iters}
    for name, (_, _, _, n) in runs.items():
        p50 = percentile_ms(times[name], 50)
        print(f"train step {name:16s} {n / 1e6:6.2f}M parameters ({4 * n / 1e6:.1f} MB float32): p50 {p50:8.1f} ms")
        result[f"{name}_params_m"] = round(n / 1e6, 3)
        result[f"{name}_step_p50_ms"] = round(p50, 1)
    base = result[f"{preset}_step_p50_ms"]
    for name in runs:
        if name != preset:
            result[f"{name}_step_vs_{preset}"] = round(result[f"{name}_step_p50_ms"] / base, 3)
    print(json.dumps(result))
    return 0


def check_paper_on_cpu(device: str) -> int:
    """Build the paper preset for real and run one chunk: the real architecture end to end.

    CompVLA only (pi0 beside it does not fit 24 GB while the first is still built in float32);
    one chunk takes minutes on a CPU, so this prints no latency figure."""
    import torch

    print(f"paper preset on {device}: building CompVLA and running one chunk (minutes; not a figure)", flush=True)
    t0 = time.perf_counter()
    policy = build("paper", device)
    built = time.perf_counter() - t0
    batch = make_batch(policy.config, device)
    t1 = time.perf_counter()
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(batch)
    ran = time.perf_counter() - t1
    n = sum(p.numel() for p in policy.parameters())
    dtypes = sorted({str(p.dtype).removeprefix("torch.") for p in policy.parameters()})
    finite = bool(torch.isfinite(chunk).all())
    print(f"built in {built:.0f} s ({n / 1e9:.2f}B parameters, {dtypes}); one chunk {tuple(chunk.shape)}, {ran:.0f} s")
    result = {
        "preset": "paper",
        "device": f"cpu ({torch.get_num_threads()} threads)",
        "check_only": True,
        "parameters_b": round(n / 1e9, 3),
        "chunk_shape": list(chunk.shape),
        "chunk_finite": finite,
        "build_s": round(built, 1),
        "chunk_s": round(ran, 1),
    }
    print(json.dumps(result))
    return 0 if finite else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="few iterations (a smoke run)")
    p.add_argument("--preset", choices=("tiny", "small", "paper"), default="tiny")
    p.add_argument("--train-step", action="store_true", help="time a training step against its peers instead")
    p.add_argument("--batch-size", type=int, default=16, help="--train-step: batch size (default 16)")
    p.add_argument("--iters", type=int, default=None, help="timed iterations (default 50, quick 10)")
    p.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    args = p.parse_args(argv)

    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if args.preset == "paper" and args.device is None and not device.startswith("cuda"):
        from services.policy.compvla import CompVLAConfig
        from services.policy.compvla.modeling_compvla import CompVLAFlowMatching

        with torch.device("meta"):
            model = CompVLAFlowMatching(CompVLAConfig.paper())
        n = sum(p.numel() for p in model.parameters())
        print(
            f"benchmarks/policy.py: --preset paper needs a CUDA GPU (bfloat16, 3 cameras, 224x224; "
            f"{n / 1e9:.2f}B parameters: built on the meta device only); torch.cuda.is_available() is False "
            "here. Run --preset tiny on the CPU, or --device cpu to build it for real and run one chunk "
            "on the CPU (about 19 GB of memory, minutes: a check that it runs, not a figure).",
            file=sys.stderr,
        )
        return 2
    if device.startswith("cuda") and not torch.cuda.is_available():
        print(f"benchmarks/policy.py: --device {device} but CUDA is not available", file=sys.stderr)
        return 2

    iters = args.iters or (10 if args.quick else 50)
    warmup = 2 if args.quick else 5
    if args.train_step:
        if args.preset == "paper":
            print("benchmarks/policy.py: --train-step times the CPU presets (tiny, small)", file=sys.stderr)
            return 2
        return measure_train_step(args.preset, device, args.batch_size, min(iters, 10))
    if args.preset == "paper" and not device.startswith("cuda"):
        return check_paper_on_cpu(device)
    t0 = time.perf_counter()
    policy = build(args.preset, device)
    pi0 = pi0_baseline_of(policy, args.preset, device)
    cfg = policy.config
    batch = make_batch(cfg, device)
    model = policy.model
    build_s = time.perf_counter() - t0

    def sync():
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    @torch.inference_mode()
    def run_compvla():
        policy.predict_action_chunk(batch)

    @torch.inference_mode()
    def run_pi0():
        pi0.predict_action_chunk(batch)

    @torch.inference_mode()
    def run_prefix():
        images, img_masks, lang_tokens, lang_masks, _ = policy._inputs(batch)
        model.compute_prefix(images, img_masks, lang_tokens, lang_masks)

    runs = {"compvla": run_compvla, "pi0": run_pi0, "prefix": run_prefix}
    times: dict[str, list[float]] = {k: [] for k in runs}
    for i in range(warmup + iters):
        for name, fn in runs.items():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            if i >= warmup:
                times[name].append(time.perf_counter() - start)

    c50, p50, pre50 = (percentile_ms(times[k], 50) for k in ("compvla", "pi0", "prefix"))
    device_name = (
        torch.cuda.get_device_name(0) if device.startswith("cuda") else f"cpu ({torch.get_num_threads()} threads)"
    )
    for name in runs:
        print(f"{name:8s} p50 {percentile_ms(times[name], 50):9.2f} ms  p99 {percentile_ms(times[name], 99):9.2f} ms")
    print(f"model built in {build_s:.1f} s, {sum(p.numel() for p in policy.parameters()) / 1e6:.1f}M parameters")
    result = {
        "preset": args.preset,
        "device": device_name,
        "dtype": cfg.dtype,
        "cameras": len([k for k in batch if camera_of(k) is not None]),
        "iters": iters,
        "compvla_p50_ms": round(c50, 3),
        "compvla_p99_ms": round(percentile_ms(times["compvla"], 99), 3),
        "pi0_p50_ms": round(p50, 3),
        "pi0_p99_ms": round(percentile_ms(times["pi0"], 99), 3),
        "pi0_prefix_p50_ms": round(pre50, 3),
        "ratio_p50": round(c50 / p50, 4),
        "extra_over_expert": round((c50 - p50) / (p50 - pre50), 4) if p50 > pre50 else None,
        "pi0_impl": "the pi0 baseline (CompVLAConfig variant=pi0: pi0's modules and embedding code), CompVLA's weights",
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
