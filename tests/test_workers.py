"""eval/workers.py: worker processes end with the command that started them."""

import subprocess
import sys
import time
from pathlib import Path

import pytest
from orphans import outlives_killed_parent

ROOT = Path(__file__).resolve().parents[1]

PARENT = """
import multiprocessing as mp, os, sys, time
from concurrent.futures import ProcessPoolExecutor
sys.path.insert(0, {root!r})
from eval.workers import die_with_parent

def work(path):
    with open(path, "w") as fh:
        fh.write(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    init = dict(initializer=die_with_parent, initargs=(os.getpid(),)) if {guard} else {{}}
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), **init) as pool:
        pool.submit(work, {pidfile!r})
        time.sleep(120)
"""


def _orphan_after_parent_killed(tmp_path, guard: bool, wait_s: float) -> bool:
    pidfile = tmp_path / f"worker_{guard}.pid"
    script = PARENT.format(root=str(ROOT), guard=guard, pidfile=str(pidfile))
    path = tmp_path / f"parent_{guard}.py"  # a file: spawned workers re-import the parent's __main__
    path.write_text(script)
    parent = subprocess.Popen([sys.executable, str(path)])
    try:
        deadline = time.monotonic() + 60
        while not (pidfile.exists() and pidfile.read_text()):
            assert time.monotonic() < deadline, "the worker never started"
            time.sleep(0.1)
        worker = int(pidfile.read_text())
    except BaseException:
        parent.kill()
        raise
    return outlives_killed_parent(parent, worker, wait_s, poll_s=0.1)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_killed_parent_takes_its_workers_with_it(tmp_path):
    assert not _orphan_after_parent_killed(tmp_path, guard=True, wait_s=10.0)
    # and without the initializer the worker would have gone on: the test can tell
    assert _orphan_after_parent_killed(tmp_path, guard=False, wait_s=2.0)
