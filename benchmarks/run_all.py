"""Run every `bench_*.py` in this folder and merge their figures into results.json.

Each benchmark script defines `run() -> dict[str, float | int | str]` of
named figures (flat). Figures from earlier runs that a script did not
produce this time are kept, so one script can be rerun alone:
`python benchmarks/run_all.py bench_sim.py`.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.json"


def main(argv: list[str]) -> int:
    scripts = [HERE / a for a in argv] if argv else sorted(HERE.glob("bench_*.py"))
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    failed = []
    for path in scripts:
        spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(spec)
        t0 = time.perf_counter()
        try:
            spec.loader.exec_module(module)
            figures = module.run()
        except Exception as exc:  # report and keep going: one broken bench must not hide the others
            print(f"[bench] {path.name} FAILED: {exc!r}", file=sys.stderr)
            failed.append(path.name)
            continue
        results.update(figures)
        print(f"[bench] {path.name} ({time.perf_counter() - t0:.1f} s)")
        for key, value in figures.items():
            print(f"  {key} = {value}")
    RESULTS.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    print(f"[bench] wrote {RESULTS}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
