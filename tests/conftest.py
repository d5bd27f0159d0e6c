"""Suite-wide pytest hooks.

The process exits with os._exit once pytest has reported everything. Native
libraries this suite loads side by side (torch's thread pools, CycloneDDS,
Rerun's and viser's threads) have segfaulted during *interpreter
finalisation*, after every test had passed and the summary was printed, turning
a green run red with no Python traceback. Skipping finalisation keeps the exit
status pytest decided. Anything a test must clean up it cleans up itself (the
Dex3 driver deletes its DDS participant on close, the studio closes its threads),
so nothing is lost by not running module teardown at exit.

Causes found and fixed so far: Dex3 participants left to the garbage collector, and the
CycloneDDS Domains kept in a module global (now deleted by an atexit handler). Without this
hook the suite still segfaulted at exit once in seven full runs (2026-12-14, after all 328
had passed), so another native teardown remains to be found. CAT_STUDIO_NORMAL_EXIT=1 turns
the hook off to look for it.
"""

from __future__ import annotations

import os
import sys

_status: list[int] = []


def pytest_sessionfinish(session, exitstatus):
    _status.append(int(exitstatus))


def pytest_unconfigure(config):
    if _status and not hasattr(config, "workerinput") and not os.environ.get("CAT_STUDIO_NORMAL_EXIT"):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status[-1])
