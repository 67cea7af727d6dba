"""Demonstrations for the replay tests: scripted episodes recorded through the eval harness and
written as a LeRobot dataset in the `shared.dataset` layout, as `compvla-recorder convert` does.

Per episode: the TCP pose, gripper width and joints sampled at 10 Hz from the in-process sim;
the compensated TCP wrench at 100 Hz, low-passed and clipped by the recorder's F/T pipeline
(paper App. B) and labelled with the recorder's compliance heuristic (k, d). No cameras (the
replay needs none). The episode's scene seed and task go into `EPISODES_META`.

A unique module name: the installed `tests` package of a dependency shadows ours.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shared.dataset import (
    ACTION_KEY,
    ACTION_NAMES,
    FPS,
    STATE_KEY,
    STATE_NAMES,
    actions_from_trajectory,
    append_episode_meta,
    state_vector,
)

REPO_ID = "local/compvla_eval_replay"
WRENCH_EVERY = 10  # ticks: 100 Hz, the rate the recorder sees the F/T on …/robot/state
FRAME_EVERY = 1000 // FPS  # ticks: 10 Hz


def record_episode(task: str, seed: int, max_seconds: float = 20.0) -> dict:
    """One scripted episode through the eval harness: its 10 Hz trajectory, 100 Hz wrench and outcome."""
    from services.cli.eval import EpisodeRunner
    from services.policy.scripted import ScriptedBackend

    runner = EpisodeRunner(ScriptedBackend(), "scripted", max_seconds=max_seconds)
    frames = {"T": [], "gripper": [], "q": []}
    wrench = []
    last = {}

    def on_tick(env, loop, out) -> None:
        if (loop.ticks - 1) % WRENCH_EVERY == 0:
            wrench.append(env.robot.wrench_tcp())
        sample = (env.robot.tcp_pose(), env.robot.measured_gripper_width(), env.joint_state()[0])
        framed = (loop.ticks - 1) % FRAME_EVERY == 0
        if framed:
            for key, value in zip(frames, sample, strict=True):
                frames[key].append(value)
        last.update(sample=sample, framed=framed)

    result = runner.run(task, seed, on_tick=on_tick)
    if not last.get("framed", True):  # the episode ended between two frames: its final pose is the next frame
        for key, value in zip(frames, last["sample"], strict=True):
            frames[key].append(value)
    return {
        "task": task,
        "seed": seed,
        "result": result,
        "T": np.array(frames["T"]),
        "gripper": np.array(frames["gripper"]),
        "q": np.array(frames["q"]),
        "wrench_100hz": np.array(wrench),
    }


def labels_at_10hz(wrench_100hz: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(k, d) at the n frames from the 100 Hz wrench: the recorder's filter, clip and heuristic."""
    from services.recorder.ft_pipeline import clip_magnitude, lowpass
    from services.recorder.labels import compliance_labels

    w = clip_magnitude(lowpass(wrench_100hz, fs=FPS * WRENCH_EVERY))
    w10 = w[:: FRAME_EVERY // WRENCH_EVERY][:n]
    if len(w10) < n:
        w10 = np.vstack([w10, np.repeat(w10[-1:], n - len(w10), axis=0)])
    return compliance_labels(w10)


def write_dataset(root: str | Path, episodes: list[dict], repo_id: str = REPO_ID) -> Path:
    """Write recorded `episodes` to `root` (which must not exist) as a LeRobot dataset; returns root."""
    from lerobot.datasets import LeRobotDataset

    features = {
        STATE_KEY: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        ACTION_KEY: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": list(ACTION_NAMES)},
    }
    ds = LeRobotDataset.create(repo_id, FPS, features, root=root, robot_type="fr3", use_videos=False)
    for index, ep in enumerate(episodes):
        n = len(ep["T"])
        k, d = labels_at_10hz(ep["wrench_100hz"], n)
        states = state_vector(ep["T"], ep["gripper"]).astype(np.float32)
        actions = actions_from_trajectory(ep["T"], ep["gripper"], ep["q"], k, d)
        for i in range(n):
            ds.add_frame({STATE_KEY: states[i], ACTION_KEY: actions[i], "task": "erase the whiteboard"})
        ds.save_episode()
        r = ep["result"]
        append_episode_meta(
            root,
            {
                "episode_index": index,
                "seed": ep["seed"],
                "task": ep["task"],
                "success": r.success,
                "metric": r.metric,
                "source": "scripted operator via tests/eval_dataset_support.py",
            },
        )
    ds.finalize()
    return Path(root)


def scripted_demonstrations(root: str | Path, task: str = "erase", seeds=(0, 1)) -> Path:
    """Record scripted episodes of `task` for `seeds` and write them as a dataset at `root`."""
    return write_dataset(root, [record_episode(task, s) for s in seeds])
