"""Shared by the tests that kill a parent process and check that its worker went with it
(tests/test_workers.py: the local pool's PR_SET_PDEATHSIG; tests/test_engines.py: Ray's own
lifetime for a killed driver)."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (dead, not yet reaped by init) is gone for our purpose
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split(")")[-1].split()[0] != "Z"


def outlives_killed_parent(parent: subprocess.Popen, worker: int, wait_s: float, poll_s: float) -> bool:
    """SIGKILL `parent` (it runs no cleanup at all), give `worker` up to `wait_s` to end, and say
    whether it is still running; a survivor is SIGKILLed so the test leaves nothing behind."""
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + wait_s
    while alive(worker) and time.monotonic() < deadline:
        time.sleep(poll_s)
    survived = alive(worker)
    if survived:
        os.kill(worker, signal.SIGKILL)
    return survived
