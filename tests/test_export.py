"""`cat-studio export --format lerobot`: the LeRobotDataset v3.0 it writes, read back two ways.

1. With pyarrow against the documented layout (recordings/README.md, "Export to LeRobot"): every
   frame, joint name and value equals the HDF5 source.
2. With LeRobot's own `LeRobotDataset` (lerobot 0.4.4, the release line that defines v3.0) in a
   separate virtual environment that this file builds once and keeps in a cache folder,
   `${XDG_CACHE_HOME:-~/.cache}/cat-studio/lerobot-<version>-<hash>`. lerobot goes in with
   --no-deps (its pins, torch<2.11 and rerun-sdk<0.27 among them, conflict with ours; only its
   dataset code runs), next to what that code imports; torch, numpy and pyarrow are this project's
   own. Building it took 1-3 min here (2 shared cores; most of it downloading datasets, pandas, av
   and their dependencies, ~300 MB); later runs reuse it. Where it cannot be built, the test skips
   and says why.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import h5py
import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from app.cli import main as cli_main
from crp.episode import EpisodeMeta, write_episode
from crp.export import ExportError, export_lerobot
from crp.lerobot import CODEBASE_VERSION, DEFAULT_FEATURES, feature_stats, merge_stats
from hands.spec import get_hand

HZ = 30.0


def _arrays(rng, n: int, T: int, *, goal: bool = True, sim: bool = True) -> dict:
    arrays = {
        "time": 12.5 + np.arange(T) / HZ,  # a wall-clock stamp: the export makes it relative
        "observations/qpos": rng.normal(size=(T, n)),
        "observations/qvel": rng.normal(size=(T, n)),
        "observations/current": 300 * rng.normal(size=(T, n)),
        "observations/wrist_pos": rng.normal(size=(T, 3)),
        "observations/wrist_quat": rng.normal(size=(T, 4)),
        "action": rng.normal(size=(T, n)),
        "q_ref": rng.normal(size=(T, n)),
        "wrist_target": rng.normal(size=(T, 7)),
    }
    if goal:
        arrays["observations/goal"] = rng.normal(size=(T, 9))
    if sim:
        arrays["sim/fingertip_forces"] = np.abs(rng.normal(size=(T, 4)))
        arrays["sim/obs_cup_pos"] = rng.normal(size=(T, 2, 3))  # 2-D: flattened to (6,) by the export
    return arrays


def _source(folder: Path, episodes: int, T: int, hand: str = "leap", seed: int = 0, **kw) -> list[Path]:
    """Synthetic episodes: alternating objects (two tasks), lengths T, T+1, ..., success on 2 of 3."""
    spec = get_hand(hand)
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(episodes):
        meta = EpisodeMeta.for_hand(
            spec,
            task="grasp",
            object=("foam_cup", "bottle")[i % 2],
            operator="demonstrator",
            seed=seed + i,
            assist_mode=("Retargeting", "CRP w/ current")[i % 2],
            metrics={"success": i % 3 != 0},
            tags=("slip",) if i == 0 else (),
            note="switched to the guard" if i == 0 else "",
        )
        arrays = _arrays(rng, len(spec.joint_names), T + i, **kw)
        if i == 0:  # a mid-take switch, stored per frame
            arrays["assist"] = [("Retargeting", "")] * 5 + [("Current guard", "")] * (T - 5)
        paths.append(write_episode(folder / f"{hand}_{seed + i:04d}.h5", meta, arrays))
    return paths


def _h5(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        out = {}
        f.visititems(
            lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None
        )
        out["joint_names"] = json.loads(f.attrs["joint_names"])
        out["current_unit"] = str(f.attrs["current_unit"])
    return out


def _expected(src: dict, dtype: str, include_sim: bool) -> dict[str, np.ndarray]:
    """Per feature, the values the documented mapping gives, cast to the exported dtype."""
    cols = {
        "observation.state": src["observations/qpos"],
        "observation.velocity": src["observations/qvel"],
        "observation.current": src["observations/current"],
        "observation.wrist_pose": np.hstack([src["observations/wrist_pos"], src["observations/wrist_quat"]]),
        "observation.goal": src["observations/goal"],
        "action": src["action"],
        "q_ref": src["q_ref"],
        "wrist_target": src["wrist_target"],
    }
    if include_sim:
        cols |= {f"sim.{k[4:]}": v.reshape(len(v), -1) for k, v in src.items() if k.startswith("sim/")}
    out = {k: v.astype(dtype) for k, v in cols.items()}
    out["timestamp"] = (src["time"] - src["time"][0]).astype(np.float32)
    return out


def _read_frames(root: Path, info: dict, ep: dict) -> dict[str, np.ndarray]:
    """One episode's rows from the data file its metadata names, as numpy (T, k) arrays."""
    path = root / info["data_path"].format(
        chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]
    )
    table = pq.read_table(path)
    rows = table.filter(pc.equal(table["episode_index"], ep["episode_index"]))
    return {
        name: np.array(rows[name].to_pylist(), dtype=info["features"][name]["dtype"])
        for name in rows.column_names
    }


def _episodes_meta(root: Path) -> list[dict]:
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    return sorted((r for f in files for r in pq.read_table(f).to_pylist()), key=lambda r: r["episode_index"])


def test_export_matches_the_documented_layout_frame_by_frame(tmp_path):
    sources = _source(tmp_path / "src", episodes=12, T=300)
    out = tmp_path / "out"
    result = export_lerobot(tmp_path / "src", out, include_sim=True, chunks_size=2, data_file_size_mb=1)
    assert result["skipped"] == [] and result["episodes"] == 12

    info = json.loads((out / "meta" / "info.json").read_text())
    frames = sum(300 + i for i in range(12))
    assert {
        k: info[k] for k in ("codebase_version", "robot_type", "fps", "total_episodes", "total_frames")
    } == {
        "codebase_version": "v3.0",
        "robot_type": "leap",
        "fps": 30,
        "total_episodes": 12,
        "total_frames": frames,
    }
    assert info["total_tasks"] == 2 and info["splits"] == {"train": "0:12"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["chunks_size"] == 2 and info["data_files_size_in_mb"] == 1
    joints = list(get_hand("leap").joint_names)
    features = info["features"]
    assert list(features)[-5:] == list(DEFAULT_FEATURES)
    for key in ("observation.state", "observation.velocity", "observation.current", "action", "q_ref"):
        assert features[key]["names"] == joints and features[key]["shape"] == [16]
    assert features["observation.current"]["unit"] == "mA"
    assert features["observation.goal"]["shape"] == [9] and features["sim.obs_cup_pos"]["shape"] == [6]
    assert features["sim.fingertip_forces"]["names"] == list(get_hand("leap").fingertip_sites)

    # sharded as LeRobot does: several files, two per chunk folder, no episode split across files
    data_files = sorted((out / "data").glob("*/*.parquet"))
    assert len(data_files) >= 3 and (out / "data" / "chunk-001").is_dir()
    assert all(f.stat().st_size < 1.1 * 2**20 for f in data_files)
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pylist()
    task_of = {r["task_index"]: r["__index_level_0__"] for r in tasks}
    assert set(task_of.values()) == {"grasp foam_cup", "grasp bottle"}

    episodes = _episodes_meta(out)
    assert [e["episode_index"] for e in episodes] == list(range(12))
    start = 0
    for ep, path in zip(episodes, sources):
        src = _h5(path)
        T = len(src["time"])
        assert (ep["length"], ep["dataset_from_index"], ep["dataset_to_index"]) == (T, start, start + T)
        assert ep["cat_studio/source"] == path.name and ep["cat_studio/success"] == (
            ep["episode_index"] % 3 != 0
        )
        mode = ("Retargeting", "CRP w/ current")[ep["episode_index"] % 2]
        assert ep["cat_studio/assist_mode"] == mode
        first = ep["episode_index"] == 0  # the per-frame mode as runs, the tags and the note
        runs = [[0, 5, "Retargeting", ""], [5, T, "Current guard", ""]] if first else [[0, T, mode, ""]]
        assert json.loads(ep["cat_studio/assist_segments"]) == runs
        assert json.loads(ep["cat_studio/tags"]) == (["slip"] if first else [])
        assert ep["cat_studio/note"] == ("switched to the guard" if first else "")
        got = _read_frames(out, info, ep)
        for key, want in _expected(src, "float32", include_sim=True).items():
            assert got[key].dtype == want.dtype and np.array_equal(got[key].reshape(want.shape), want), key
        assert np.array_equal(got["frame_index"], np.arange(T))
        assert np.array_equal(got["index"], np.arange(start, start + T))
        assert {task_of[t] for t in got["task_index"]} == {
            f"grasp {('foam_cup', 'bottle')[ep['episode_index'] % 2]}"
        }
        assert ep["tasks"] == [task_of[int(got["task_index"][0])]]
        state = _expected(src, "float32", False)["observation.state"].astype(np.float64)
        assert ep["stats/observation.state/max"] == state.max(axis=0).tolist()
        assert np.allclose(ep["stats/observation.state/mean"], state.mean(axis=0), rtol=1e-12, atol=0)
        assert ep["stats/observation.state/count"] == [T]
        start += T
    # one row group per episode: a reader can fetch an episode without decoding its neighbours
    assert sum(pq.ParquetFile(f).metadata.num_row_groups for f in data_files) == 12

    stats = json.loads((out / "meta" / "stats.json").read_text())
    every = np.vstack([_h5(p)["observations/current"] for p in sources]).astype(np.float32).astype(np.float64)
    assert stats["observation.current"]["min"] == every.min(axis=0).tolist()
    assert stats["observation.current"]["count"] == [frames]
    assert np.allclose(stats["observation.current"]["mean"], every.mean(axis=0), rtol=1e-9)
    assert np.allclose(stats["observation.current"]["std"], every.std(axis=0), rtol=1e-9)
    assert set(stats) == set(features)


def test_statistics_follow_numpy_per_episode_and_merge_like_the_concatenation():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(7, 4)), 5 + 2 * rng.normal(size=(300, 4))
    sa, sb = feature_stats(a), feature_stats(b)
    for q_key, q in {"q01": 0.01, "q50": 0.5, "q99": 0.99}.items():
        assert np.allclose(sb[q_key], np.quantile(b, q, axis=0), rtol=0, atol=1e-12)
    assert np.array_equal(sa["min"], a.min(axis=0)) and sa["count"].tolist() == [7]
    both, merged = np.vstack([a, b]), merge_stats(sa, sb)
    assert np.array_equal(merged["max"], both.max(axis=0)) and merged["count"].tolist() == [307]
    assert np.allclose(merged["mean"], both.mean(axis=0), rtol=1e-12)
    assert np.allclose(merged["std"], both.std(axis=0), rtol=1e-12)
    # quantiles do not merge exactly: LeRobot (and so the export) takes their count-weighted mean
    assert np.allclose(merged["q50"], (7 * sa["q50"] + 300 * sb["q50"]) / 307, rtol=1e-12)
    ints = feature_stats(np.arange(5, dtype=np.int64)[:, None])
    assert ints["min"].dtype == np.int64 and ints["mean"].tolist() == [2.0]


def test_float64_export_keeps_values_bit_exact_and_sim_needs_include_sim(tmp_path):
    (path,) = _source(tmp_path / "src", episodes=1, T=20)
    out = tmp_path / "out"
    export_lerobot(tmp_path / "src", out, dtype="float64")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert not any(k.startswith("sim.") for k in info["features"])
    assert info["features"]["action"]["dtype"] == "float64"
    (ep,) = _episodes_meta(out)
    got = _read_frames(out, info, ep)
    for key, want in _expected(_h5(path), "float64", include_sim=False).items():
        assert np.array_equal(got[key].reshape(want.shape), want), key


def test_dex3_export_names_its_joints_and_the_tau_est_unit(tmp_path):
    _source(tmp_path / "src", episodes=2, T=8, hand="dex3_right")
    export_lerobot(tmp_path / "src", tmp_path / "out")
    info = json.loads((tmp_path / "out" / "meta" / "info.json").read_text())
    assert info["robot_type"] == "dex3_right"
    current = info["features"]["observation.current"]
    assert current["unit"] == "Nm" and current["names"] == list(get_hand("dex3_right").joint_names)
    assert current["shape"] == [7]


def test_invalid_and_incompatible_files_are_skipped_with_reasons_or_refused_with_strict(tmp_path, capsys):
    src = tmp_path / "src"
    _source(src, episodes=3, T=10)
    (src / "broken.h5").write_bytes(b"not hdf5")
    (src / "take.h5.partial").write_bytes(b"")
    _source(src / "dex3", episodes=1, T=10, hand="dex3_left", seed=100)  # another hand
    _source(src / "nogoal", episodes=1, T=10, seed=200, goal=False)  # lacks the goal pose the others have
    out = tmp_path / "out"

    assert cli_main(["export", str(src), "--format", "lerobot", "--out", str(out), "--json"]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["episodes"] == 3
    reasons = {Path(s["file"]).name: s["error"] for s in result["skipped"]}
    assert set(reasons) == {"broken.h5", "take.h5.partial", "dex3_left_0100.h5", "leap_0200.h5"}
    assert "not a readable HDF5 file" in reasons["broken.h5"]
    assert "crash leftover" in reasons["take.h5.partial"]
    assert "hand 'dex3_left' differs from the dataset's 'leap'" in reasons["dex3_left_0100.h5"]
    assert "(the dataset takes the layout of 3 of 5 episodes)" in reasons["dex3_left_0100.h5"]
    assert "lacks ['observations/goal']" in reasons["leap_0200.h5"]
    provenance = json.loads((out / "meta" / "cat_studio.json").read_text())
    assert {Path(s["file"]).name for s in provenance["skipped"]} == set(reasons)

    strict_out = tmp_path / "strict"
    assert cli_main(["export", str(src), "--format", "lerobot", "--out", str(strict_out), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "--strict: 4 of 7 files cannot be exported" in err and "broken.h5" in err and "leap_0200.h5" in err
    assert not strict_out.exists() and not (tmp_path / "strict.partial").exists()


def test_out_is_never_clobbered_unless_it_is_a_lerobot_dataset_and_overwrite_is_given(tmp_path):
    _source(tmp_path / "src", episodes=1, T=5)
    out = tmp_path / "out"
    export_lerobot(tmp_path / "src", out)
    with pytest.raises(ExportError, match="exists; choose another --out, or pass --overwrite"):
        export_lerobot(tmp_path / "src", out)
    _source(tmp_path / "src", episodes=2, T=5, seed=10)
    assert export_lerobot(tmp_path / "src", out, overwrite=True)["episodes"] == 3
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="is not a LeRobot dataset"):
        export_lerobot(tmp_path / "src", tmp_path / "notes", overwrite=True)
    assert (tmp_path / "notes" / "keep.txt").read_text() == "mine"
    with pytest.raises(ExportError, match="would contain the episodes"):
        export_lerobot(tmp_path / "src", tmp_path)
    with pytest.raises(ExportError, match="no valid episode"):
        (tmp_path / "empty").mkdir()
        export_lerobot(tmp_path / "empty", tmp_path / "out2")


def test_inspect_recognises_an_export_and_flags_a_missing_data_file(tmp_path, capsys):
    sources = _source(tmp_path / "src", episodes=4, T=30)
    out = tmp_path / "out"
    export_lerobot(tmp_path / "src", out)
    assert cli_main(["inspect", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["format"] == f"lerobot {CODEBASE_VERSION}" and s["fps"] == 30 and s["invalid"] == []
    assert (s["episodes"], s["frames"]) == (4, sum(30 + i for i in range(4)))
    assert s["tasks"] == {"grasp foam_cup": 2, "grasp bottle": 2} and s["hands"] == {"leap": 4}
    assert s["success_rate"] == pytest.approx(2 / 4)  # episodes 1 and 2 of 0..3 succeed
    current = np.vstack([_h5(p)["observations/current"] for p in sources]).astype(np.float32)
    joint = get_hand("leap").joint_names[3]
    assert s["current_range"]["leap"][joint] == [float(current[:, 3].min()), float(current[:, 3].max())]
    assert s["source"] == str((tmp_path / "src").resolve())

    assert cli_main(["inspect", str(out)]) == 0
    assert "format: lerobot v3.0, 30 fps, 1 data files" in capsys.readouterr().out
    (out / "data" / "chunk-000" / "file-000.parquet").unlink()
    assert cli_main(["inspect", str(out), "--json"]) == 1
    (problem,) = json.loads(capsys.readouterr().out)["invalid"]
    assert problem["file"].endswith("file-000.parquet") and "missing" in problem["error"]

    old = tmp_path / "v21" / "meta"
    old.mkdir(parents=True)
    (old / "info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 30}))
    assert cli_main(["inspect", str(old.parent), "--json"]) == 1
    (problem,) = json.loads(capsys.readouterr().out)["invalid"]
    assert "codebase_version 'v2.1', expected 'v3.0'" in problem["error"]


# --- LeRobot's own loader, in its own environment ---------------------------------------------------
LEROBOT = "lerobot==0.4.4"
# PyPI's recent torchvision wheels link CUDA torch libraries and fail to import beside our CPU torch;
# 0.16.2 is the newest that imports without its compiled operators. LeRobot imports torchvision at
# module level but calls it only for images and video, which an export has none of.
TORCHVISION = "torchvision==0.16.2"
LEROBOT_DEPS = (  # lerobot 0.4.4's declared ranges, for what its dataset code imports
    "datasets>=4.0,<5",
    "huggingface-hub>=0.34.2,<0.36",
    "av>=15,<16",
    "accelerate>=1.10,<2",
    "pandas<3",  # datasets 4.x and lerobot 0.4 predate pandas 3
)
BUILD_TIMEOUT_S = 1200


def _env_spec() -> str:
    """What the environment is made of; it is rebuilt when this changes (another project venv too)."""
    return json.dumps([LEROBOT, TORCHVISION, *LEROBOT_DEPS, sys.prefix])


def _env_dir() -> Path:
    digest = hashlib.sha256(_env_spec().encode()).hexdigest()[:8]
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "cat-studio" / f"lerobot-{LEROBOT.split('==')[1]}-{digest}"


def _run(cmd: list, timeout: float) -> str | None:
    """None on success, else the reason (the command and the tail of its output)."""
    try:
        proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return f"{' '.join(map(str, cmd[:6]))} ... timed out after {timeout:.0f} s"
    if proc.returncode:
        tail = (proc.stdout + proc.stderr).strip().splitlines()[-4:]
        return f"{' '.join(map(str, cmd[:6]))} ... exited {proc.returncode}: {' | '.join(tail)}"
    return None


@pytest.fixture(scope="session")
def lerobot_python() -> Path:
    """The Python of a virtual environment with lerobot 0.4.4, built on first use and kept.

    It sees this project's own site-packages after its own (a .pth file), so LeRobot runs on our
    torch, numpy and pyarrow; pip leaves packages outside the environment alone.
    """
    env, spec = _env_dir(), _env_spec()
    python, ready = env / "bin" / "python", env / ".ready"
    env.parent.mkdir(parents=True, exist_ok=True)
    with open(env.parent / f".{env.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # one build at a time, however many test processes
        if ready.is_file() and ready.read_text() == spec and python.exists():
            return python
        shutil.rmtree(env, ignore_errors=True)  # an interrupted build
        ours = sorted({sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]})
        reason = _run([sys.executable, "-m", "venv", env], 120)
        if reason is None:
            site = subprocess.check_output(
                [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"]
            )
            Path(site.decode().strip(), "_cat_studio_parent.pth").write_text("\n".join(ours) + "\n")
        steps = [
            ([python, "-m", "pip", "install", "-q", *LEROBOT_DEPS], BUILD_TIMEOUT_S),
            ([python, "-m", "pip", "install", "-q", "--no-deps", TORCHVISION, LEROBOT], 600),
            ([python, "-c", "from lerobot.datasets.lerobot_dataset import LeRobotDataset"], 300),
        ]
        for cmd, timeout in steps:
            reason = reason or _run(cmd, timeout)
        if reason:
            pytest.skip(f"cannot build the lerobot environment in {env}: {reason}")
        ready.write_text(spec)
    return python


CHECK_SCRIPT = r'''
"""Runs inside the lerobot environment: load an export with LeRobotDataset and dump what it returns;
write a reference dataset with LeRobot's own writer and list how our files differ from it."""
import json, sys
from pathlib import Path
import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.compute_stats import aggregate_stats, compute_episode_stats
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.utils import DEFAULT_FEATURES

root, work = Path(sys.argv[1]), Path(sys.argv[2])
ds = LeRobotDataset("cat-studio/export", root=root)
features = ds.meta.features
ours = [k for k in features if k not in DEFAULT_FEATURES]
arrays, report, problems, episode_stats = {}, {"episodes": []}, [], []
for e in range(ds.num_episodes):
    ep = ds.meta.episodes[e]
    items = [ds[i] for i in range(ep["dataset_from_index"], ep["dataset_to_index"])]
    for key in features:
        arrays[f"{e}/{key}"] = np.stack([np.asarray(it[key]) for it in items])
    report["episodes"].append({"tasks": sorted({it["task"] for it in items}), "length": len(items)})
    episode_stats.append(compute_episode_stats({k: arrays[f"{e}/{k}"] for k in features}, features))
np.savez(work / "frames.npz", **arrays)
report |= {"num_episodes": ds.num_episodes, "num_frames": ds.num_frames, "fps": ds.fps,
           "names": {k: features[k]["names"] for k in features}}

# ACT-style action chunks: the padding must start exactly after the last frame of episode 0
deltas = {"action": [i / ds.fps for i in range(5)]}
chunked = LeRobotDataset("cat-studio/export", root=root, delta_timestamps=deltas)
last = ds.meta.episodes[0]["dataset_to_index"] - 1
report["pad_at_end_of_episode_0"] = chunked[last - 1]["action_is_pad"].tolist()

# our per-episode and global statistics against LeRobot's definitions
STATS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
rows = [r for f in sorted((root / "meta/episodes").glob("*/*.parquet")) for r in pq.read_table(f).to_pylist()]
ours_by_ep = [{k: {s: np.array(r[f"stats/{k}/{s}"]) for s in STATS} for k in features} for r in rows]
for e, (mine, theirs) in enumerate(zip(ours_by_ep, episode_stats)):
    for k in features:
        # LeRobot's std is sqrt(E[x^2] - E[x]^2) in the data's float32: it agrees with ours to ~1e-4
        scale = max(1.0, float(np.abs(theirs[k]["max"]).max()), float(np.abs(theirs[k]["min"]).max()))
        for s in STATS[:5]:  # quantiles: ours exact, LeRobot's from a histogram
            if not np.allclose(mine[k][s], theirs[k][s], rtol=1e-4, atol=1e-5 * scale):
                problems.append(f"episode {e} stats/{k}/{s}: ours {mine[k][s]}, LeRobot's {theirs[k][s]}")
for k, per in aggregate_stats(ours_by_ep).items():
    for s, v in per.items():
        if not np.allclose(ds.meta.stats[k][s], v, rtol=1e-9, atol=1e-12):
            problems.append(f"stats.json {k}/{s}: ours {ds.meta.stats[k][s]}, aggregate_stats {v}")

# a reference dataset of the same features, written by LeRobot itself from the first two episodes
spec = {k: {**features[k], "shape": tuple(features[k]["shape"])} for k in ours}
ref = LeRobotDataset.create("cat-studio/ref", fps=ds.fps, features=spec, root=work / "ref",
                            robot_type=ds.meta.robot_type, use_videos=False)
ref.meta.update_chunk_settings(chunks_size=ds.meta.chunks_size,
                               data_files_size_in_mb=ds.meta.data_files_size_in_mb)
for e in range(min(2, ds.num_episodes)):
    for i in range(report["episodes"][e]["length"]):
        frame = {k: arrays[f"{e}/{k}"][i].astype(features[k]["dtype"]) for k in ours}
        ref.add_frame({**frame, "task": report["episodes"][e]["tasks"][0]})
    ref.save_episode()
ref.finalize()
a = json.loads((root / "meta/info.json").read_text())
b = json.loads((work / "ref/meta/info.json").read_text())
if list(a) != list(b):
    problems.append(f"info.json keys {list(a)}, LeRobot's {list(b)}")
for key in ("codebase_version", "robot_type", "chunks_size", "data_files_size_in_mb",
            "video_files_size_in_mb", "fps", "data_path", "video_path", "features"):
    if a[key] != b[key]:
        problems.append(f"info.json {key}: ours {a[key]}, LeRobot's {b[key]}")

def schema(path, meta_key=None):
    s = pq.read_schema(path)
    meta = json.loads(s.metadata[meta_key]) if meta_key else None
    return [(f.name, str(f.type)) for f in s], meta

first = "chunk-000/file-000.parquet"
mine, hf_mine = schema(root / "data" / first, b"huggingface")
theirs, hf_theirs = schema(work / "ref/data" / first, b"huggingface")
if mine != theirs or hf_mine["info"]["features"] != hf_theirs["info"]["features"]:
    problems.append(f"data file schema: ours {mine} {hf_mine}, LeRobot's {theirs} {hf_theirs}")
mine = dict(schema(root / "meta/episodes" / first)[0])
for name, typ in schema(work / "ref/meta/episodes" / first)[0]:
    if mine.get(name) != typ:
        problems.append(f"episodes column {name}: ours {mine.get(name)}, LeRobot's {typ}")
mine, pd_mine = schema(root / "meta/tasks.parquet", b"pandas")
theirs, pd_theirs = schema(work / "ref/meta/tasks.parquet", b"pandas")
if mine != theirs or pd_mine["index_columns"] != pd_theirs["index_columns"]:
    problems.append(f"tasks.parquet: ours {mine} {pd_mine}, LeRobot's {theirs} {pd_theirs}")
report["problems"] = problems
(work / "report.json").write_text(json.dumps(report))
'''


@pytest.mark.slow
@pytest.mark.timeout(BUILD_TIMEOUT_S + 900)
def test_lerobot_dataset_loads_the_export_with_the_source_values(tmp_path, lerobot_python):
    sources = _source(tmp_path / "src", episodes=6, T=400)
    out = tmp_path / "out"
    result = export_lerobot(tmp_path / "src", out, include_sim=True, chunks_size=2, data_file_size_mb=1)
    assert result["data_files"] >= 2  # LeRobot must stitch episodes from several files
    work = tmp_path / "work"
    work.mkdir()
    script = work / "check.py"
    script.write_text(CHECK_SCRIPT)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env |= {"HF_HOME": str(tmp_path / "hf"), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    proc = subprocess.run(
        [str(lerobot_python), str(script), str(out), str(work)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads((work / "report.json").read_text())
    assert report["problems"] == []
    assert (report["num_episodes"], report["num_frames"], report["fps"]) == (
        6,
        sum(400 + i for i in range(6)),
        30,
    )
    joints = list(get_hand("leap").joint_names)
    assert report["names"]["observation.state"] == joints and report["names"]["action"] == joints
    assert report["pad_at_end_of_episode_0"] == [False, False, True, True, True]
    frames = np.load(work / "frames.npz")
    for e, path in enumerate(sources):
        src = _h5(path)
        T = len(src["time"])
        assert report["episodes"][e] == {"tasks": [f"grasp {('foam_cup', 'bottle')[e % 2]}"], "length": T}
        for key, want in _expected(src, "float32", include_sim=True).items():
            got = frames[f"{e}/{key}"]
            assert got.dtype == want.dtype and np.array_equal(got.reshape(want.shape), want), (e, key)
        assert np.array_equal(frames[f"{e}/frame_index"], np.arange(T))
        assert np.array_equal(frames[f"{e}/episode_index"], np.full(T, e))
