"""Training: `compvla-policy train` runs lerobot-train's own entry on a dataset in
the `shared.dataset` layout; the tiny model overfits a small dataset from the recorder (the
session's recorded erase demonstrations, `erase_demos`: chunk error down more than 10x) on the
CPU; `lerobot-train --policy.type=compvla` finds the plugin; the pi0 baseline trains through the
same wrapper and serves as pi0:DIR; bad datasets are clear errors.

The other tests use a small dataset written with lerobot's writer (tests/policy_dataset_support.py,
32x32 images: quicker to train on). The recorded demonstrations hold channels that are a
constant plus numerical noise (the angular twist while the tool keeps its orientation); the
policy floors the action std (`action_min_std`) so that they are not learned as signal."""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from compvla_test_support import ROOT, script

torch = pytest.importorskip("torch")
pytest.importorskip("lerobot")
pytest.importorskip("accelerate")

from policy_dataset_support import REPO_ID, write_dataset  # noqa: E402

CAMERAS = ("front", "side")  # the tiny preset's two cameras
CHECKPOINT = ("checkpoints", "last", "pretrained_model")
ENV = {"HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "2"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """2 episodes x 30 frames, two 32x32 video cameras (lerobot's writer; stands in for a
    recording converted by `compvla-recorder convert`)."""
    return write_dataset(tmp_path_factory.mktemp("data") / "ds", episodes=2, length=30, cameras=CAMERAS)


def run(args, timeout=300, env=None):
    return subprocess.run(
        args, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env={**os.environ, **ENV, **(env or {})}
    )


def train(dataset, out, *extra, timeout=300):
    r = run([sys.executable, "-m", "services.policy.cli", "train", "--dataset", str(dataset), "--out", str(out),
             "--preset", "tiny", "--device", "cpu", "--num-workers", "0", *extra], timeout=timeout)  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-5000:]
    return r


def losses(output: str) -> list[float]:
    return [float(x) for x in re.findall(r"\bloss:([0-9.]+)", output)]


def chunk_errors(checkpoint, dataset, n_samples=20):
    """MSE (normalised units, valid steps, all 26 channels) of the predicted chunk against the
    dataset's, with fixed flow noise: for an untrained model of the checkpoint's configuration
    and statistics, and for the trained checkpoint. Also per part for the report."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from services.policy.compvla import CompVLAPolicy

    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.device = "cpu"
    trained = CompVLAPolicy.from_pretrained(checkpoint, config=cfg)
    pre, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint))
    torch.manual_seed(0)
    untrained = CompVLAPolicy(cfg)
    stats = {k: v for k, v in trained.state_dict().items() if k.startswith(("state_stats.", "action_stats."))}
    untrained.load_state_dict(stats, strict=False)

    ds = LeRobotDataset(REPO_ID, root=dataset, delta_timestamps={"action": [i / 10 for i in range(cfg.chunk_size)]})
    idx = np.linspace(0, len(ds) - 1, n_samples).round().astype(int)
    batch = pre(torch.utils.data.default_collate([ds[int(i)] for i in idx]))
    g = torch.Generator().manual_seed(7)
    noise = (
        torch.randn(len(idx), cfg.chunk_size, cfg.max_action_dim, generator=g),
        torch.randn(len(idx), cfg.chunk_size, cfg.max_compliance_dim, generator=g),
    )
    valid = (~batch["action_is_pad"]).float()[..., None]
    out = {}
    for name, policy in (("untrained", untrained), ("trained", trained)):
        sq = (policy.predict_action_chunk(batch, noise=noise) - batch["action"]) ** 2 * valid
        out[name] = {
            part: float(sq[..., s].sum() / (valid.sum() * (s.stop - s.start)))
            for part, s in (("all", slice(0, 26)), ("motion", slice(0, 7)), ("k_d", slice(7, 19)), ("q", slice(19, 26)))
        }
    return out


@pytest.mark.timeout(900)  # ~150 s on a quiet 2-core host with the shared recording; several times that under load
def test_tiny_model_overfits_recorded_demonstrations_through_lerobot_train(erase_demos, tmp_path):
    _, dataset = erase_demos  # two erase demonstrations from compvla-recorder demos + convert
    out = tmp_path / "run"
    # A learning rate 200x the paper's peak, a short warmup and decay: few steps on the CPU.
    r = train(dataset, out, "--steps", "400", "--batch-size", "16", "--lr", "5e-3", "--warmup-steps", "20",
              "--decay-steps", "400", "--decay-lr", "5e-4", "--log-freq", "40", timeout=900)  # fmt: skip
    # The wrapper prints the lerobot-train command it runs; lerobot's own trainer ran it.
    cmd = next(line for line in r.stdout.splitlines() if "running HF_HUB_OFFLINE=1 lerobot-train" in line)
    assert "--policy.type=compvla" in cmd and f"--dataset.root={dataset}" in cmd and "--wandb.enable=false" in cmd
    log = r.stdout + r.stderr
    assert "Start offline training" in log and "End of training" in log
    history = losses(log)
    assert len(history) == 10 and history[-1] < 0.5 * history[0], history
    # The wrapper recorded lerobot's tracker lines into RUN/loss.csv and drew RUN/loss.png.
    from services.policy.loss_curve import read_rows, rows_from_log

    rows = read_rows(out / "loss.csv")
    assert [int(r["step"]) for r in rows] == list(range(40, 401, 40))
    assert np.allclose([r["loss"] for r in rows], history, atol=6e-4)  # the log prints 3 decimals
    assert all(r["loss_compliance"] > 0 for r in rows)
    assert [r["step"] for r in rows_from_log(log)] == [r["step"] for r in rows]
    assert (out / "loss.png").read_bytes()[:4] == b"\x89PNG"

    ckpt = out.joinpath(*CHECKPOINT)
    for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "train_config.json"):
        assert (ckpt / name).is_file(), name
    config = json.loads((ckpt / "config.json").read_text())
    assert (config["type"], config["preset"], config["variant"]) == ("compvla", "tiny", "compvla")
    train_cfg = json.loads((ckpt / "train_config.json").read_text())
    assert train_cfg["optimizer"]["type"] == "adamw" and train_cfg["scheduler"]["type"] == "cosine_decay_with_warmup"
    assert (train_cfg["optimizer"]["lr"], train_cfg["scheduler"]["decay_lr"]) == (5e-3, 5e-4)
    assert config["action_min_std"] == 0.01

    errors = chunk_errors(ckpt, dataset)
    print(f"training loss {history[0]:.3f} -> {history[-1]:.3f}; chunk error {errors}")
    before, after = errors["untrained"]["all"], errors["trained"]["all"]
    assert after * 10 < before, errors
    # Far better than predicting the dataset's mean (normalised MSE 1).
    assert after < 0.2, errors

    # The checkpoint is what `compvla-policy serve --policy compvla:DIR` loads.
    from services.policy.model_backend import load_model_backend

    backend = load_model_backend("compvla", str(ckpt), "cpu")
    assert backend.cameras == ("front", "wrist") and backend.policy_name() == "compvla:run/000400"


def test_paper_defaults_in_the_lerobot_command(dataset, tmp_path):
    r = run([script("compvla-policy"), "train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--dry-run",
             "--init-from-pi0", str(tmp_path / "nope")])  # fmt: skip
    assert r.returncode == 2 and "--init-from-pi0" in r.stderr and "no config.json" in r.stderr
    r = run([script("compvla-policy"), "train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--dry-run",
             "--policy.freeze_vision_encoder=true"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    cmd = r.stdout.split("lerobot-train ", 1)[1].split()
    assert cmd[:3] == ["--policy.discover_packages_path=services.policy.compvla", "--policy.type=compvla",
                       "--policy.preset=paper"]  # fmt: skip
    for opt in ("--batch_size=32", "--steps=100000", "--policy.gradient_checkpointing=true", "--wandb.enable=false"):
        assert opt in cmd
    assert cmd[-1] == "--policy.freeze_vision_encoder=true"  # passed through last
    assert not (tmp_path / "run").exists()

    from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig

    from services.policy.compvla import CompVLAConfig

    cfg = CompVLAConfig.paper()
    assert cfg.get_optimizer_preset() == AdamWConfig(
        lr=2.5e-5, betas=(0.9, 0.95), eps=1e-8, weight_decay=0.01, grad_clip_norm=1.0
    )
    assert cfg.get_scheduler_preset() == CosineDecayWithWarmupSchedulerConfig(
        num_warmup_steps=1000, num_decay_steps=30000, peak_lr=2.5e-5, decay_lr=2.5e-6
    )
    assert not cfg.push_to_hub  # lerobot-train needs no hub repo id


def test_small_preset_trains_with_its_cpu_recipe(dataset, tmp_path):
    """--preset small fills the options left unset from its recipe (from scratch: a higher peak
    rate, the cosine over the run's steps); an option given on the command line wins."""
    r = run([script("compvla-policy"), "train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--dry-run",
             "--preset", "small", "--steps", "5000"])  # fmt: skip
    assert r.returncode == 0, r.stderr
    cmd = r.stdout.split("lerobot-train ", 1)[1].split()
    for opt in ("--policy.preset=small", "--batch_size=16", "--steps=5000", "--policy.optimizer_lr=0.0003",
                "--policy.scheduler_warmup_steps=300", "--policy.scheduler_decay_steps=5000",
                "--policy.scheduler_decay_lr=3e-05", "--num_workers=0"):  # fmt: skip
        assert opt in cmd, (opt, cmd)
    assert "--policy.gradient_checkpointing=true" not in cmd
    r = run([script("compvla-policy"), "train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--dry-run",
             "--preset", "small", "--lr", "1e-3", "--batch-size", "8"])  # fmt: skip
    cmd = r.stdout.split("lerobot-train ", 1)[1].split()
    assert "--policy.optimizer_lr=0.001" in cmd and "--batch_size=8" in cmd and "--steps=6000" in cmd


def test_bad_dataset_and_output_dirs_are_clear_errors(dataset, tmp_path):
    def train_err(ds, out=None):
        r = run([script("compvla-policy"), "train", "--dataset", str(ds), "--out", str(out or tmp_path / "run"),
                 "--dry-run"])  # fmt: skip
        assert r.returncode == 2, r.stdout + r.stderr
        return r.stderr

    assert "no such directory" in train_err(tmp_path / "missing")
    assert "not a LeRobot dataset (no meta/info.json)" in train_err(tmp_path)
    bad = tmp_path / "bad"
    (bad / "meta").mkdir(parents=True)
    info = json.loads((dataset / "meta" / "info.json").read_text())
    info["features"]["action"]["shape"] = [19]
    info["fps"] = 30
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    err = train_err(bad)
    assert "does not fit the CompVLA layout" in err and "'action' has shape [19]" in err and "fps is 30" in err
    assert "no meta/stats.json" in err
    assert "exists" in train_err(dataset, out=dataset)


def plugin_distribution_installed() -> bool:
    try:
        importlib.metadata.distribution("lerobot_policy_compvla")
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


@pytest.mark.parametrize("discovery", ["discover_packages_path", "plugin_distribution"])
def test_lerobot_train_finds_the_compvla_plugin(dataset, tmp_path, discovery):
    """The lerobot-train console script itself, --policy.type=compvla: through
    --policy.discover_packages_path, or through the installed lerobot_policy_compvla distribution."""
    flags = ["--policy.discover_packages_path=services.policy.compvla"]
    if discovery == "plugin_distribution":
        if not plugin_distribution_installed():
            pytest.skip("lerobot_policy_compvla is not installed (pip install --no-deps -e ./lerobot_policy_compvla)")
        flags = []
    out = tmp_path / "run"
    r = run([script("lerobot-train"), *flags, "--policy.type=compvla", "--policy.preset=tiny", "--policy.device=cpu",
             f"--dataset.repo_id={REPO_ID}", f"--dataset.root={dataset}", f"--output_dir={out}", "--steps=2",
             "--batch_size=4", "--num_workers=0", "--log_freq=1", "--wandb.enable=false"])  # fmt: skip
    assert r.returncode == 0, r.stderr[-5000:]
    assert len(losses(r.stdout + r.stderr)) == 2
    assert json.loads(out.joinpath(*CHECKPOINT, "config.json").read_text())["type"] == "compvla"


def infer_erase(backend, images):
    """One chunk from `backend` for the erase instruction seen in `images`, the TCP pointing down:
    25 finite twists."""
    state = SimpleNamespace(
        stamp_ns=0, tcp_pose=np.array([0.45, 0.0, 0.25, 0.0, 1.0, 0.0, 0.0]), wrench_tcp=np.zeros(6), gripper_width=0.04
    )
    chunk = backend.infer(SimpleNamespace(images=images, instruction="erase the whiteboard", state=state))
    assert chunk.twists.shape == (25, 6) and np.isfinite(chunk.twists).all()
    return chunk


def test_pi0_baseline_trains_with_the_wrapper_and_serves_stiff(dataset, tmp_path):
    from safetensors import safe_open

    from services.policy.ablations import POSITION_K
    from services.policy.model_backend import load_model_backend

    out = tmp_path / "pi0run"
    r = train(dataset, out, "--baseline", "pi0", "--steps", "4", "--batch-size", "4", "--log-freq", "1")
    assert "--policy.variant=pi0" in r.stdout and "--policy pi0:" in r.stdout
    log = r.stdout + r.stderr
    assert "loss_action:" in log and "loss_compliance" not in log  # L = L_a
    ckpt = out.joinpath(*CHECKPOINT)
    assert json.loads((ckpt / "config.json").read_text())["variant"] == "pi0"
    with safe_open(str(ckpt / "model.safetensors"), framework="pt") as f:
        keys = list(f.keys())
    assert keys and not [k for k in keys if "compliance" in k]  # no compliance expert at all

    with pytest.raises(ValueError, match="serve it as pi0:"):
        load_model_backend("compvla", str(ckpt), "cpu")
    backend = load_model_backend("pi0", str(ckpt), "cpu")
    assert backend.name == "pi0" and backend.policy_name() == "pi0:pi0run/000004"

    chunk = infer_erase(backend, {cam: np.zeros((32, 32, 3), dtype=np.uint8) for cam in CAMERAS})
    np.testing.assert_array_equal(chunk.stiffness, np.tile(POSITION_K, (25, 1)))
    np.testing.assert_array_equal(chunk.displacement, np.zeros((25, 6)))


def test_a_converted_recording_trains_and_serves(erase_demos, tmp_path):
    """The recorder's output (two erase demonstrations, cameras front and wrist, 224x224 video)
    through `compvla-policy train` and into the compvla:DIR backend."""
    from services.policy.model_backend import load_model_backend

    _, dataset = erase_demos
    out = tmp_path / "erase"
    r = train(dataset, out, "--steps", "10", "--batch-size", "8", "--log-freq", "5")
    history = losses(r.stdout + r.stderr)
    assert len(history) == 2 and all(np.isfinite(history)), history
    backend = load_model_backend("compvla", str(out.joinpath(*CHECKPOINT)), "cpu")
    assert set(backend.cameras) == {"front", "wrist"}

    chunk = infer_erase(backend, {cam: np.full((224, 224, 3), 128, dtype=np.uint8) for cam in backend.cameras})
    assert (chunk.stiffness >= 0).all() and np.isfinite(chunk.displacement).all()


def test_loss_curve_from_a_saved_log_and_its_errors(tmp_path):
    from services.policy.cli import main
    from services.policy.loss_curve import LossCurveError, rows_from_log

    def line(step, loss):
        tracker = f"step:{step} smpl:3K ep:35 epch:0.09 loss:{loss} lr:1.0e-04 loss_action:1.5"
        return f"INFO 2026-12-17 09:12:45 ot_train.py:641 {tracker}"

    # lerobot prints the step abbreviated from 1000 on ("1K" for 1000-1499): the interval fills it in.
    steps = ["200", "400", "600", "800", "1K", "1K", "1K", "2K"]
    log = "\r".join(["Training: 3%|", *(line(s, 40.0 - i) for i, s in enumerate(steps))])
    rows = rows_from_log(log)
    assert [int(r["step"]) for r in rows] == [200, 400, 600, 800, 1000, 1200, 1400, 1600]
    assert rows[4]["loss"] == 36.0 and rows[4]["loss_action"] == 1.5 and rows[4]["lr"] == 1e-4
    with pytest.raises(LossCurveError, match="exactly"):
        rows_from_log(line("1K", 3.0))
    saved = tmp_path / "train.log"
    saved.write_text(log)
    assert main(["loss-curve", str(tmp_path), "--log", str(saved)]) == 0
    assert (tmp_path / "loss.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["loss-curve", str(tmp_path / "none")]) == 2  # no loss.csv: a clear error, no traceback
    assert main(["loss-curve", str(tmp_path), "--log", str(tmp_path / "missing.log")]) == 2


def test_loss_recorder_survives_lerobot_init_logging(tmp_path):
    """lerobot-train clears the root logger's handlers at start: the recorder still sees its
    tracker lines (and nothing else)."""
    import logging

    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
    from lerobot.utils.utils import init_logging

    from services.policy.loss_curve import LossRecorder, read_rows

    root = logging.getLogger()
    saved = root.handlers[:], root.level
    recorder = LossRecorder(tmp_path / "run" / "loss.csv")
    root.addFilter(recorder)
    try:
        init_logging()
        meters = {"loss": AverageMeter("loss", ":.3f"), "lr": AverageMeter("lr", ":0.1e")}
        tracker = MetricsTracker(16, 1600, 10, meters, initial_step=1200)
        tracker.loss, tracker.lr = 5.25, 3e-4
        logging.info("Start offline training")
        logging.info(tracker)
    finally:
        root.removeFilter(recorder)
        root.handlers[:], _ = saved
        root.setLevel(saved[1])
    rows = read_rows(tmp_path / "run" / "loss.csv")
    assert [(r["step"], r["loss"], r["lr"], r["epoch"]) for r in rows] == [(1200, 5.25, 3e-4, 12.0)]
    with (tmp_path / "run" / "loss.csv").open("a") as f:
        f.write("1400,12.1,5.2e")  # a run killed mid-number
    assert len(read_rows(tmp_path / "run" / "loss.csv")) == 1


def test_chunk_queries_decode_only_the_current_frames_images(tmp_path, monkeypatch):
    """`dataset_queries.install()`: a sample's action chunk comes from the action column alone
    (the same tensors as lerobot's whole-row query), so only the sampled frame's own camera
    images are decoded, not those of the 25 frames its chunk spans."""
    import datasets
    import torch
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from services.policy import dataset_queries

    root = write_dataset(tmp_path / "ds", episodes=2, length=30, cameras=CAMERAS, use_videos=False)
    chunk = {"action": [i / 10 for i in range(25)]}
    reader = dataset_reader.DatasetReader
    monkeypatch.setattr(reader, "_query_hf_dataset", reader._query_hf_dataset)  # undone after the test
    decodes = []
    decode = datasets.Image.decode_example
    monkeypatch.setattr(datasets.Image, "decode_example", lambda im, *a, **k: decodes.append(1) or decode(im, *a, **k))

    def items(ds):
        decodes.clear()
        out = [ds[i] for i in (0, 7, 29, 30, 52, 59)]
        return out, len(decodes)

    before, decoded_before = items(LeRobotDataset(REPO_ID, root=root, delta_timestamps=chunk))
    assert dataset_queries.install() is True
    after, decoded_after = items(LeRobotDataset(REPO_ID, root=root, delta_timestamps=chunk))
    assert decoded_after == 6 * len(CAMERAS)  # the sampled frames' own images, nothing more
    assert decoded_before >= 25 * decoded_after  # lerobot 0.6.1's row query decodes the whole chunk's
    for x, y in zip(before, after, strict=True):
        assert x.keys() == y.keys()
        for key, value in x.items():
            assert torch.equal(value, y[key]) if isinstance(value, torch.Tensor) else value == y[key], key
    assert after[1]["action"].shape == (25, 26) and after[2]["action_is_pad"].sum() == 24  # the episode's end pads


def test_small_preset_trains_saves_reloads_and_serves_the_same_chunk(erase_demos, tmp_path):
    """The small preset through lerobot-train on a recorded dataset; its checkpoint saved again
    and reloaded through the serve path plans the very chunk the first load plans."""
    import shutil

    import torch

    from services.policy.model_backend import load_model_backend

    _, dataset = erase_demos
    out = tmp_path / "small"
    r = train(dataset, out, "--preset", "small", "--steps", "2", "--batch-size", "4", "--log-freq", "1")
    history = losses(r.stdout + r.stderr)
    assert history and all(np.isfinite(history)), history
    ckpt = out.joinpath(*CHECKPOINT)
    first = load_model_backend("compvla", str(ckpt), "cpu")
    assert first.config.preset == "small"
    resaved = tmp_path / "resaved"
    first.policy.save_pretrained(resaved)
    for f in ckpt.glob("policy_*"):  # the processors (normalisation statistics, tokenizer) as trained
        shutil.copy(f, resaved / f.name)
    second = load_model_backend("compvla", str(resaved), "cpu")
    images = {cam: np.full((224, 224, 3), 128, dtype=np.uint8) for cam in first.cameras}
    torch.manual_seed(0)
    a = infer_erase(first, images)
    torch.manual_seed(0)
    b = infer_erase(second, images)
    for field in ("twists", "gripper", "stiffness", "displacement"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
