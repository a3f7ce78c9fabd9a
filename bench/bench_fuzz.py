"""The deep fuzz run, before a release: every surface of the fuzz suite (tests/test_fuzz.py,
tests/train/test_fuzz_checkpoints.py) at many examples with a fresh seed, and the outcome counts.

CI runs the same tests derandomised at 12 examples a surface, plus every case a deep run found
(kept as an ``@example``). A deep run must end with 0 crashes (panics, bare exceptions), 0 silent
wrong results and 0 hangs (each case has a hard timeout); a failure prints the falsifying example
to keep.

    python bench/bench_fuzz.py                       # 1000 examples a surface, a fresh seed
    python bench/bench_fuzz.py --examples 300 --seed 7
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SUITES = ["tests/test_fuzz.py", "tests/train/test_fuzz_checkpoints.py"]
OUTCOMES = ["identical", "changed as expected", "typed error", "crash", "silent wrong"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--examples", type=int, default=1000, help="examples per surface (default 1000)")
    parser.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: a fresh one, printed)")
    parser.add_argument("--out", type=Path, default=None, help="write the counts as JSON here")
    args = parser.parse_args(argv)
    seed = args.seed if args.seed is not None else secrets.randbelow(2**32)
    with tempfile.TemporaryDirectory() as work:
        counts_file = Path(work) / "counts.json"
        env = {**os.environ, "FNAV_FUZZ_EXAMPLES": str(args.examples), "FNAV_FUZZ_SEED": str(seed),
               "FNAV_FUZZ_COUNTS": str(counts_file)}
        print(f"fuzz: {args.examples} examples a surface, seed {seed}", flush=True)
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                               f"--hypothesis-seed={seed}", *SUITES], cwd=ROOT, env=env)
        elapsed = time.perf_counter() - started
        counts = json.loads(counts_file.read_text()) if counts_file.exists() else {}
    # The suites' own outcome names beyond the common ones (e.g. "verify reports", "fell back, naming it").
    columns = OUTCOMES + sorted({o for outcome in counts.values() for o in outcome} - set(OUTCOMES))
    rows = ["| surface | cases | " + " | ".join(columns) + " |", "|---|---:|" + "---:|" * len(columns)]
    for surface, outcome in sorted(counts.items()):
        rows.append(f"| {surface} | {sum(outcome.values())} | " + " | ".join(str(outcome.get(o, 0)) for o in columns)
                    + " |")
    print("\n".join(rows))
    print(f"pytest exit {done.returncode} after {elapsed:.0f} s (seed {seed}); a hang ends the run with a traceback")
    if args.out is not None:
        args.out.write_text(json.dumps({"examples": args.examples, "seed": seed, "exit": done.returncode,
                                        "seconds": round(elapsed), "counts": counts}, indent=1))
    return done.returncode


if __name__ == "__main__":
    sys.exit(main())
