"""Plant one-line bugs, one at a time, and check that the test suite catches each.

    python benchmarks/planted_bugs.py            # all bugs; a table and JSON
    python benchmarks/planted_bugs.py --only 3 7 # some of them

Each bug is a textual edit of one line in a copy of the repository (the working tree is
never touched). The unchanged copy's suite must pass first; then each bug's copy runs
the suite with `-x`, and a bug counts as caught when pytest fails. The first failing
test is printed beside each bug, so that a catch for the wrong reason shows. A bug whose `old` text is no longer in its file is reported as "stale" (the code
moved): update the table rather than let it pass silently.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (what the bug does, file, old text, new text)
BUGS: list[tuple[str, str, str, str]] = [
    ("the previous action is never updated (stale control cost)",
     "softfinger_env/envs/base.py", "        self._prev_action = a\n", "        pass\n"),
    ('obs["markers"] scaled by 1/120 instead of 1/100',
     "softfinger_env/envs/base.py", '{"markers": _markers_entry(gt.markers_mm[1:] - gt.markers_mm[0])}',
     '{"markers": _markers_entry(gt.markers_mm[1:] - gt.markers_mm[0]) * np.float32(100 / 120)}'),
    ('obs["target"] scaled by 1/120 instead of 1/100',
     "softfinger_env/envs/base.py", '"target": _markers_entry(self.target.markers_mm),',
     '"target": _markers_entry(self.target.markers_mm) * np.float32(100 / 120),'),
    ('obs["pressure"] is the command, not the measured (lagging) pressure',
     "softfinger_env/envs/base.py", "np.clip(gt.pressure_kpa / self.max_kpa", "np.clip(gt.pressure_command_kpa / self.max_kpa"),
    ("tip_error_mm computed from the first marker",
     "softfinger_env/envs/base.py", '"tip_error_mm": float(err[-1])', '"tip_error_mm": float(err[0])'),
    ("the shadow finger ignores payload and stiffness",
     "softfinger_env/envs/base.py", "for s in (self.sim, self.shadow):\n            s.set_tip_payload(self.tip_payload_g)",
     "for s in (self.sim,):\n            s.set_tip_payload(self.tip_payload_g)"),
    ("direction_true threshold 0.5 -> 5 mm",
     "softfinger_env/sim/finger.py", "direction=self._direction(tip, 0.5)", "direction=self._direction(tip, 5.0)"),
    ("extracted markers not relative to the reference dot, plus a 0.3 mm offset",
     "perception/labels.py", "return normalise_to_reference(pts, pts[0], 1.0)", "return pts + 0.3"),
    ("the 70 mm marker dot moved by 0.3 mm in the model",
     "softfinger_env/sim/mjcf.py", "add_dot(body, k, seg_m)", "add_dot(body, k, seg_m + (0.3e-3 if k == 2 else 0.0))"),
    ("the default loss weights beta reversed",
     "perception/model.py", "beta: tuple[float, float, float] = (3.0, 5.0, 10.0)",
     "beta: tuple[float, float, float] = (10.0, 5.0, 3.0)"),
    ("reward sign flipped",
     "softfinger_env/envs/base.py", '"reward_marker": -errors["marker_error_mm"]', '"reward_marker": errors["marker_error_mm"]'),
    ("up and down chambers swapped",
     "softfinger_env/sim/finger.py", "self.data.ctrl[:] = np.clip(p, 0.0, pmax)", "self.data.ctrl[:] = np.clip(p[[1, 0, 2, 3]], 0.0, pmax)"),
    ("method B without dilation",
     "perception/preprocess.py", "mask = cv2.dilate(mask, kernel, iterations=self.morphology_iterations)", "mask = mask"),
    ("diagonal margin 0",
     "perception/directions.py", "diagonal_margin_deg: float = 5.0", "diagonal_margin_deg: float = 0.0"),
    ("success judged on the tip error instead of the mean marker error",
     "softfinger_env/envs/base.py", 'bool(e["marker_error_mm"] <= self.success_threshold_mm)',
     'bool(e["tip_error_mm"] <= self.success_threshold_mm)'),
    ("method A divides by 256",
     "perception/preprocess.py", "dtype=np.float32) / np.float32(255.0)", "dtype=np.float32) / np.float32(256.0)"),
    ("a random start's control cost counted from zero pressure instead of the start",
     "softfinger_env/envs/base.py", "self._prev_action = pressure_to_action(pressure_kpa, self.max_kpa, dtype=np.float64)",
     "self._prev_action = -np.ones(4)"),
]


# Top-level folders that are not part of the project (the tests' own tests/data stays).
_NOT_COPIED = {".git", ".venv", "mutants", "runs", "out", "data"}


def _ignore(folder: str, names: list[str]) -> set[str]:
    skip = {n for n in names if n == "__pycache__" or n.endswith(".egg-info")}
    if Path(folder).resolve() == ROOT:
        skip |= _NOT_COPIED & set(names)
    return skip


def run_suite(copy: Path, workers: int) -> tuple[int, list[str]]:
    """pytest -x in `copy`, importing the copy rather than the installed package."""
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-n", str(workers)]
    proc = subprocess.run(cmd, cwd=copy, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(copy)})
    failed = [ln.split(" - ")[0].removeprefix("FAILED ") for ln in proc.stdout.splitlines() if ln.startswith("FAILED")]
    return proc.returncode, failed


def plant(copy: Path, file: str, old: str, new: str) -> bool:
    path = copy / file
    text = path.read_text()
    if text.count(old) != 1:
        return False
    path.write_text(text.replace(old, new))
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", type=int, nargs="*", help="bug numbers (1-based) to plant")
    ap.add_argument("--workers", type=int, default=2, help="pytest-xdist workers per run")
    args = ap.parse_args()
    chosen = args.only or list(range(1, len(BUGS) + 1))
    for n in chosen:
        if not 1 <= n <= len(BUGS):
            ap.error(f"--only takes numbers in 1..{len(BUGS)}, got {n}")
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "repo"
        shutil.copytree(ROOT, base, ignore=_ignore)
        # The unplanted copy must pass, or a "caught" would mean nothing.
        code, failed = run_suite(base, args.workers)
        if code != 0:
            raise SystemExit(f"the suite fails on the unchanged copy ({failed[:3]}); fix that first")
        print("baseline: the suite passes on the unchanged copy", flush=True)
        for n in chosen:
            what, file, old, new = BUGS[n - 1]
            copy = Path(tmp) / f"bug{n}"
            shutil.copytree(base, copy)
            if not plant(copy, file, old, new):
                results.append({"n": n, "bug": what, "result": "stale"})
                print(f"{n:2d} STALE   {what} ({file}: text not found once)", flush=True)
                continue
            t0 = time.perf_counter()
            code, failed = run_suite(copy, args.workers)
            caught = code != 0
            results.append({"n": n, "bug": what, "result": "caught" if caught else "MISSED",
                            "first_failing_test": failed[0] if failed else None,
                            "seconds": round(time.perf_counter() - t0, 1)})
            print(f"{n:2d} {'caught' if caught else 'MISSED'}  {what}" + (f"  <- {failed[0]}" if failed else ""), flush=True)
            shutil.rmtree(copy)
    caught = sum(r["result"] == "caught" for r in results)
    print(json.dumps({"planted": len(results), "caught": caught, "results": results}, indent=1))
    return 0 if caught == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
