"""Dataset build time for a paper-size teleop collection, from synthetic episode files.

Generating the paper's 550 demonstrations with the scripted demonstrator takes
far too long for a benchmark, so this writes *synthetic* episode files of the
paper's size instead: 550 episodes x 300 frames (10 s at 30 Hz; the paper
averages 10.2 s) for the LEAP hand (16 joints), every dataset of the schema plus
the privileged `sim/fingertip_forces` group, written with `crp.episode.EpisodeWriter`
in one batch each. Then `crp.data.build_dataset` turns the folder into the
paper's samples (teleop layout, H = K = 10, 80/20 split): reading and
validating every file, intent velocity, current smoothing, windows, chunks,
normalization and the manifest hash. Only the build is timed as `dataset_build_s`;
the companion figures say what was built.

Figures:
  dataset_build_s                  build_dataset on the synthetic paper-size folder
  dataset_build_source             what the folder is (synthetic, sizes)
  dataset_build_episodes, _frames  its size
  dataset_build_train_samples, _eval_samples, _obs_mb   what came out (obs: float32 windows)
  dataset_synthetic_write_s        writing the 550 files (not part of the build)
  dataset_files_mb                 their size on disk
  dataset_build_peak_rss_mb        peak resident memory of a fresh process that imports crp.data and
                                   builds the same dataset (goal <= 1024); _baseline_mb: the same
                                   process before the build (imports)
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from crp.data import build_dataset
from crp.episode import EpisodeMeta, EpisodeWriter
from hands.spec import get_hand

EPISODES = 550
FRAMES = 300
HZ = 30.0


def _episode_arrays(rng: np.random.Generator, spec) -> dict[str, np.ndarray]:
    """One plausible episode: random-walk commands inside the joint limits, q lagging them."""
    n = len(spec.joint_names)
    lo, hi = np.asarray(spec.lower), np.asarray(spec.upper)
    steps = rng.normal(scale=0.01, size=(FRAMES, n))
    q_cmd = np.clip(lo + (hi - lo) * rng.uniform(0.2, 0.8, n) + np.cumsum(steps, axis=0), lo, hi)
    q = np.vstack([q_cmd[:1], q_cmd[:-1]]) + rng.normal(scale=0.002, size=(FRAMES, n))
    current = 300.0 * (q_cmd - q) + rng.normal(scale=5.0, size=(FRAMES, n))
    wrist = np.tile([0.0, 0.0, 0.15], (FRAMES, 1)) + np.cumsum(rng.normal(scale=1e-3, size=(FRAMES, 3)), 0)
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (FRAMES, 1))
    return {
        "time": np.arange(FRAMES) / HZ,
        "observations/qpos": q,
        "observations/qvel": np.gradient(q, 1 / HZ, axis=0),
        "observations/current": current,
        "observations/wrist_pos": wrist,
        "observations/wrist_quat": quat,
        "action": q_cmd,
        "q_ref": q_cmd,
        "wrist_target": np.hstack([wrist, quat]),
        "sim/fingertip_forces": np.abs(rng.normal(size=(FRAMES, len(spec.fingertip_sites)))),
    }


def _write_collection(folder: Path) -> float:
    spec = get_hand("leap")
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    for i in range(EPISODES):
        task, obj = ("free_space", "") if i >= 500 else ("grasp", f"object{i // 50}")
        meta = EpisodeMeta.for_hand(spec, task=task, object=obj, operator="synthetic", seed=i)
        writer = EpisodeWriter(folder / f"ep{i:04d}.h5", meta)
        writer.append(_episode_arrays(rng, spec))
        writer.finish({"success": True})
    return time.perf_counter() - t0


# VmHWM (the process's own high-water mark, reset by exec) rather than ru_maxrss, which a child
# inherits from the process that forked it
PEAK_SCRIPT = """
import json, sys
from crp.data import build_dataset
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
before = hwm()
build_dataset(sys.argv[1], "teleop", H=10, K=10, eval_fraction=0.2, seed=0)
print(json.dumps({"before": before, "peak": hwm()}))
"""


def peak_rss(folder: Path) -> dict:
    """MB: peak RSS of a fresh process building the dataset of `folder`, and before it (Linux)."""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", PEAK_SCRIPT, str(folder)], cwd=root, capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def run() -> dict:
    with tempfile.TemporaryDirectory(prefix="bench_dataset_") as tmp:
        folder = Path(tmp)
        write_s = _write_collection(folder)
        files_mb = sum(f.stat().st_size for f in folder.glob("*.h5")) / 2**20
        t0 = time.perf_counter()
        ds = build_dataset(folder, "teleop", H=10, K=10, eval_fraction=0.2, seed=0)
        build_s = time.perf_counter() - t0
        rss = peak_rss(folder)
    return {
        "dataset_build_s": round(build_s, 2),
        "dataset_build_source": (
            f"synthetic EpisodeWriter files, {EPISODES} x {FRAMES} frames, leap 16 joints, teleop"
        ),
        "dataset_build_episodes": len(ds.episodes),
        "dataset_build_frames": EPISODES * FRAMES,
        "dataset_build_train_samples": len(ds.train),
        "dataset_build_eval_samples": len(ds.eval),
        "dataset_build_obs_mb": round((ds.train.obs.nbytes + ds.eval.obs.nbytes) / 2**20, 1),
        "dataset_synthetic_write_s": round(write_s, 2),
        "dataset_files_mb": round(files_mb, 1),
        "dataset_build_peak_rss_mb": round(rss["peak"], 1),
        "dataset_build_peak_rss_baseline_mb": round(rss["before"], 1),
    }


if __name__ == "__main__":
    for k, v in run().items():
        print(f"{k} = {v}")
