"""Mutation score of the test suite on the core modules (mutmut), with every survivor.

    pip install -e ".[test,mutation]"
    python benchmarks/mutation_score.py                 # run (or resume) mutmut, then report
    python benchmarks/mutation_score.py --report-only   # report the last run
    python benchmarks/mutation_score.py --diffs         # also print each survivor's diff

Which modules are mutated, and how, is `[tool.mutmut]` in pyproject.toml: the
environment's step, observation and reward (`envs/base.py`, `envs/reach.py`,
`envs/track.py`), targets and pressure paths (`envs/targets.py`, `sim/paths.py`), label extraction (`perception/labels.py`), preprocessing
(`perception/preprocess.py`) and the loss (`perception/model.py`). mutmut works in
`mutants/` (git-ignored) and only runs the tests that reach a mutated function; a second
run resumes and re-checks only what changed. On 2 cores a full run takes tens of minutes.

The score counts killed mutants (a test failed, or the mutant timed out or crashed)
over all mutants that tests reach; mutants that no test reaches are listed apart.
Not part of CI.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _mutmut(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).with_name("mutmut")
    if not exe.exists():
        raise SystemExit('mutmut is not installed here: pip install -e ".[test,mutation]"')
    return subprocess.run([str(exe), *args], cwd=ROOT, capture_output=True, text=True, check=check)


def read_results() -> dict[str, str]:
    """Mutant name -> status ("killed", "survived", "no tests", "timeout", ...)."""
    out = _mutmut("results", "--all", "true").stdout
    status = {}
    for line in out.splitlines():
        name, sep, st = line.strip().rpartition(": ")
        if sep and name:
            status[name] = st.strip()
    return status


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--report-only", action="store_true", help="do not run mutmut, report its last results")
    ap.add_argument("--max-children", type=int, default=2, help="parallel mutant workers (default 2)")
    ap.add_argument("--diffs", action="store_true", help="print the diff of every survivor")
    ap.add_argument("--target", type=float, default=85.0, help="mutation score to meet, %% (exit 1 below it)")
    args = ap.parse_args()

    seconds = None
    if not args.report_only:
        t0 = time.perf_counter()
        run = _mutmut("run", "--max-children", str(args.max_children), check=False)
        seconds = round(time.perf_counter() - t0, 1)
        if run.returncode not in (0, 1):  # mutmut exits 1 when mutants survive
            sys.stderr.write(run.stdout[-3000:] + run.stderr[-3000:])
            raise SystemExit(f"mutmut run failed with exit code {run.returncode}")
    status = read_results()
    if not status:
        raise SystemExit('no mutmut results: run without --report-only first')
    counts = Counter(status.values())
    killed = sum(counts[s] for s in ("killed", "timeout", "segfault"))
    survived = sorted(k for k, v in status.items() if v in ("survived", "suspicious"))
    untested = sorted(k for k, v in status.items() if v == "no tests")
    reached = killed + len(survived)
    per_module: dict[str, Counter[str]] = {}
    for name, st in status.items():
        module = name.split(".x", 1)[0].split(".xǁ", 1)[0]
        per_module.setdefault(module, Counter())[st] += 1
    report = {
        "mutants": len(status),
        "by_status": dict(counts),
        "mutation_score_percent": round(100.0 * killed / reached, 1) if reached else None,
        "per_module": {m: dict(c) for m, c in sorted(per_module.items())},
        "survivors": survived,
        "not_reached_by_any_test": untested,
        "run_seconds": seconds,
    }
    print(json.dumps(report, indent=1, ensure_ascii=False))
    if args.diffs:
        for name in survived:
            print(_mutmut("show", name, check=False).stdout)
    score = report["mutation_score_percent"] or 0.0
    return 0 if score >= args.target else 1


if __name__ == "__main__":
    raise SystemExit(main())
