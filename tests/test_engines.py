"""eval/engines.py: the local pool and Ray run the same work, with the same results.

The Ray tests need the optional `cluster` extra (`pip install -e ".[cluster]"`, which `make test`
installs) and skip without it. They are kept small for a shared 2-core machine: a private Ray with
2 CPUs runs a tiny evaluation that the local pool also runs; a two-node cluster on this machine
(`ray start --head` and a second `ray start --address`, one CPU each) loses a driver that is
killed while its task runs, then runs a 10-demo collect and loses its second node mid-run. No
timing assertions: every wait is a bounded poll for a state.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from orphans import alive, outlives_killed_parent

from eval.engines import EngineError, LocalEngine, Task, import_ray, make_engine

ROOT = Path(__file__).resolve().parents[1]
HAVE_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(
    not HAVE_RAY,
    reason='Ray is not installed: it is the optional `cluster` extra (pip install -e ".[cluster]")',
)

# --- work that reports where it ran (module level: workers import it by name) -----------------

_SETUPS = []  # in a worker: how often its setup ran


def _count_setup(tag: str) -> None:
    _SETUPS.append(tag)


def _where(item: int) -> tuple[int, int, int]:
    return item, os.getpid(), len(_SETUPS)


def _check_setup_once(results: list, n: int) -> None:
    assert sorted(r[0] for r in results) == list(range(n))  # every item once
    assert all(setups == 1 for _, _, setups in results)  # one setup per worker process, not per item


# --- no Ray needed ---------------------------------------------------------------------------


def test_engine_flags_make_the_engine_or_say_what_is_wrong(monkeypatch):
    import tyro

    from eval.collect import Config as CollectConfig
    from eval.runner import Config as EvalConfig
    from hands.argcheck import ConfigError

    engine = make_engine("local", workers=3)
    assert isinstance(engine, LocalEngine) and engine.workers == 3 and not engine.remote
    with pytest.raises(EngineError, match="--ray-address needs --engine ray"):
        make_engine("local", ray_address="auto")
    with pytest.raises(EngineError, match="unknown engine 'spark'; engines: local, ray"):
        make_engine("spark")
    cfg = tyro.cli(CollectConfig, args="--task grasp --engine ray --ray-address auto".split())
    assert (cfg.engine, cfg.ray_address) == ("ray", "auto")
    assert tyro.cli(CollectConfig, args=["--task", "grasp"]).engine == "local"  # today's by default
    cfg = tyro.cli(EvalConfig, args="--engine ray --ray-address 10.0.0.5:6379 --ray-model-gpus 1".split())
    assert (cfg.engine, cfg.ray_address, cfg.ray_model_gpus, cfg.ray_model_cpus) == (
        "ray",
        "10.0.0.5:6379",
        1.0,
        1,
    )
    with pytest.raises(ConfigError, match="--ray-address 'auto': expected none with --engine local"):
        CollectConfig(task="board_wipe", ray_address="auto").validate()
    with pytest.raises(ConfigError, match="--ray-model-cpus/--ray-model-gpus need --engine ray"):
        EvalConfig(ray_model_gpus=1.0).validate()
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(EngineError, match=r'--engine ray needs Ray.*pip install -e "\.\[cluster\]"'):
        import_ray()
    with pytest.raises(EngineError, match="needs Ray"):
        make_engine("ray")
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None)
    with pytest.raises(ConfigError, match="--engine 'ray': expected local: Ray is not installed"):
        CollectConfig(task="board_wipe", engine="ray").validate()


def test_local_pool_sets_each_worker_up_once():
    results = list(LocalEngine(2).map_unordered(Task(_where, _count_setup, ("x",)), range(6)))
    _check_setup_once(results, 6)
    assert len({pid for _, pid, _ in results}) <= 2 and os.getpid() not in {pid for _, pid, _ in results}


def test_a_training_run_again_continues_what_its_first_attempt_saved(tmp_path, monkeypatch):
    """Ray runs a task again whose node died; a training planned as a fresh start must then
    continue the run the first attempt left (a fresh start would refuse that folder)."""
    import dataclasses
    from types import SimpleNamespace

    import crp.train
    from eval import runner as E

    seen = []
    monkeypatch.setattr(
        crp.train, "train", lambda cfg: seen.append(cfg.resume) or SimpleNamespace(best_path=cfg.out)
    )
    cfg = E.Config(out=tmp_path, size="tiny", workers=1, progress=False)
    plan = E.ModelPlan("wipe_current", "wipe", "teleop_wrist")
    train_cfg = dataclasses.replace(E.train_config(cfg, plan, tmp_path, tmp_path / "m"), resume=False)
    (tmp_path / "m").mkdir()
    assert E._train_one(("wipe_current", train_cfg, None))[2] is None
    (tmp_path / "m" / "train_state.pt").write_bytes(b"")  # what an attempt cut off leaves
    assert E._train_one(("wipe_current", train_cfg, None))[2] is None
    assert seen == [False, True]


# --- a private Ray in this process (ray.init with 2 CPUs) ------------------------------------


def _records(out: Path) -> dict[str, dict]:
    """episodes.jsonl by key, without the one field that differs between runs (wall time)."""
    recs = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return {r["key"]: {k: v for k, v in r.items() if k != "wall_s"} for r in recs}


@pytest.fixture(scope="class")
def private_ray():
    """ray.init with 2 CPUs in this process, for one class's tests (then it ends, before the
    cluster's tests start theirs). Its workers import this file's helpers by module name, so
    tests/ goes on the PYTHONPATH they inherit."""
    import ray

    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT / "tests"), str(ROOT), before) if p)
    try:
        ray.init(
            address="local",
            num_cpus=2,
            include_dashboard=False,
            logging_level="warning",
            object_store_memory=256 * 2**20,
        )
    finally:
        if before is None:
            os.environ.pop("PYTHONPATH")
        else:
            os.environ["PYTHONPATH"] = before
    yield ray
    ray.shutdown()


@needs_ray
class TestPrivateRay:
    def test_ray_sets_each_worker_process_up_once(self, private_ray):
        from eval.engines import RayEngine

        engine = RayEngine()  # joins the Ray this process runs and leaves it running
        results = list(engine.map_unordered(Task(_where, _count_setup, ("x",)), range(6)))
        # a request no node can meet is an error, not a task pending for ever
        with pytest.raises(EngineError, match="asks for 1 GPU.*the Ray cluster has 0"):
            list(engine.map_unordered(Task(_where, gpus=1), range(1)))
        engine.close()
        assert private_ray.is_initialized()
        _check_setup_once(results, 6)
        assert os.getpid() not in {pid for _, pid, _ in results}  # tasks ran in Ray's workers

    def test_ray_evaluation_gives_the_local_engines_results(self, private_ray, tmp_path):
        """A tiny evaluation (demos, models with checkpoint selection, episodes) on a local Ray with
        2 CPUs gives what the local 2-worker pool gives for the same seeds: outcome records (but
        wall times), selection rollouts and the demos' recorded data."""
        from crp.episode import read_episode
        from eval import runner as E

        only = ("board_wipe", "card_pick")
        runs = {}
        for engine in ("local", "ray"):
            out = tmp_path / engine
            cfg = E.Config(out=out, size="tiny", only=only, workers=2, engine=engine, progress=False)
            assert E.main(cfg) == 0
            runs[engine] = out
        local, ray_ = (_records(runs[e]) for e in ("local", "ray"))
        assert len(local) == 8 and local.keys() == ray_.keys()  # 6 wiping (2 operators x 3 modes) + 2 card
        assert not [k for k, r in local.items() if r["error"]]
        for key in local:
            assert json.dumps(ray_[key], sort_keys=True) == json.dumps(local[key], sort_keys=True), key
        for model in ("card_current", "card_no_current"):
            picked = [json.loads((runs[e] / "models" / model / "selection.json").read_text()) for e in runs]
            assert picked[0] == picked[1]
        demos = sorted(p.relative_to(runs["local"]) for p in runs["local"].glob("data/*/*.h5"))
        assert demos and demos == sorted(p.relative_to(runs["ray"]) for p in runs["ray"].glob("data/*/*.h5"))
        assert not list(runs["ray"].glob("data/*/.*.landing"))  # the driver's writes all finished
        for rel in demos:
            a, b = read_episode(runs["local"] / rel), read_episode(runs["ray"] / rel)
            np.testing.assert_array_equal(a.action, b.action)
            np.testing.assert_array_equal(a.current, b.current)
        assert json.loads((runs["ray"] / "results.json").read_text())["meta"]["engine"] == "ray"
        # each engine resumes the other's run: nothing is collected, trained or run again
        for engine, out in (("local", runs["ray"]), ("ray", runs["local"])):
            cfg = E.Config(out=out, size="tiny", only=only, workers=2, engine=engine, progress=False)
            assert E.main(cfg) == 0
            log = (out / "eval.log").read_text().split(f"engine={engine}")[-1]
            assert "episodes: 8 done earlier, 0 to run" in log and "collecting" not in log
            assert "models: training" not in log
            assert len((out / "episodes.jsonl").read_text().splitlines()) == 8


# --- a two-node cluster on this machine ------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the test cluster's own token, so that whichever ~/.ray/auth_token this machine holds is not used
TOKEN = uuid.uuid4().hex + uuid.uuid4().hex


def _env(**extra: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    env.update(RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=TOKEN, **extra)
    return env


class Node:
    """`ray start --block` in a session of its own: killing its process group kills the node
    (raylet, agents and workers) at once, as a machine that loses power would."""

    def __init__(self, log: Path, args: list[str], scratch: Path):
        self.log = log
        cmd = [sys.executable, "-m", "ray.scripts.scripts", "start", "--block", "--disable-usage-stats"]
        # every node of this machine needs its own agent port (the default is one fixed port)
        cmd += [f"--dashboard-agent-listen-port={_free_port()}", *args]
        env = _env(CAT_STUDIO_SCRATCH=str(scratch))
        with log.open("w") as fh:
            self.proc = subprocess.Popen(
                cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
        deadline = time.monotonic() + 240
        while "Ray runtime started" not in log.read_text():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.kill()
                pytest.fail(f"ray start did not come up:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)

    def kill(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    pytest.importorskip("ray")
    tmp = tmp_path_factory.mktemp("cluster")
    temp_dir = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths must fit
    port = _free_port()
    head = Node(
        tmp / "head.log",
        ["--head", f"--port={port}", "--num-cpus=1", "--include-dashboard=false", f"--temp-dir={temp_dir}"],
        tmp / "scratch_head",
    )
    yield {"address": f"127.0.0.1:{port}", "tmp": tmp}
    head.kill()
    shutil.rmtree(temp_dir, ignore_errors=True)


DRIVER = """
import os, sys, time
from eval.engines import RayEngine, Task

def hold(path):
    with open(path, "w") as fh:
        fh.write(str(os.getpid()))
    time.sleep(600)

engine = RayEngine(sys.argv[1])
for _ in engine.map_unordered(Task(hold), [sys.argv[2]]):
    pass
"""


@needs_ray
def test_a_killed_driver_leaves_no_work_on_the_cluster(cluster, tmp_path):
    script, pidfile = tmp_path / "driver.py", tmp_path / "worker.pid"
    script.write_text(DRIVER)
    log = (tmp_path / "driver.log").open("w")
    driver = subprocess.Popen(
        [sys.executable, str(script), cluster["address"], str(pidfile)], stdout=log, stderr=log, env=_env()
    )
    try:
        deadline = time.monotonic() + 180
        while not (pidfile.exists() and pidfile.read_text()):
            assert driver.poll() is None and time.monotonic() < deadline, (
                tmp_path / "driver.log"
            ).read_text()
            time.sleep(0.2)
        worker = int(pidfile.read_text())
    except BaseException:
        driver.kill()
        raise
    survived = outlives_killed_parent(driver, worker, wait_s=120, poll_s=0.2)
    assert not survived, "the task of a killed driver went on running on the cluster"


@needs_ray
def test_two_node_collect_survives_losing_a_node_mid_run(cluster):
    from crp.episode import read_episode

    tmp = cluster["tmp"]
    scratch, out = tmp / "scratch_node2", tmp / "demos"
    node2 = Node(tmp / "node2.log", [f"--address={cluster['address']}", "--num-cpus=1"], scratch)
    cmd = [sys.executable, "-m", "app.cli", "collect", "--task", "board_wipe", "--episodes", "10"]
    cmd += ["--seed", "40", "--engine", "ray", "--ray-address", cluster["address"], "--out", str(out)]
    log = tmp / "collect.log"
    with log.open("w") as fh:
        driver = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=_env())
    try:
        # kill the second node while one of its workers is recording a demo: one that began since
        # the previous look (a demo takes ~0.3 s or more, so it cannot be finished by the kill)
        deadline, before, in_flight = time.monotonic() + 300, None, []
        while not in_flight:
            assert driver.poll() is None, f"collect ended before node 2 recorded a demo:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"node 2 never recorded a demo:\n{log.read_text()[-3000:]}"
            now = set(scratch.glob("cat-collect-*/*.h5.partial"))
            in_flight = sorted(now - before) if before is not None else []
            before = now
            time.sleep(0.02)
        node2.kill()
        assert in_flight[0].exists()  # cut off: node 2 never finished that demo
        node2_workers = [int(p.name.split("-")[2]) for p in scratch.glob("cat-collect-*")]
        rc = driver.wait(timeout=400)
    finally:
        driver.kill()
        node2.kill()
    assert rc == 0, log.read_text()[-3000:]
    names = sorted(p.name for p in out.glob("*.h5"))
    assert names == [f"board_wipe_s{s:06d}.h5" for s in range(40, 50)]
    assert [read_episode(out / n).meta.seed for n in names] == list(range(40, 50))
    lost = in_flight[0].name.removesuffix(".partial")
    assert lost in names  # the demo cut off with node 2 was recorded again on the head (Ray's retry)
    assert node2_workers and not [pid for pid in node2_workers if alive(pid)]
