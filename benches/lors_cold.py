"""Cold `placerec lors` calls against numpy's Algorithm 1 in the same run (issue 12, item 3).

Each call is a fresh process, so its `solve_ms` (Gram + solve) includes every one-time cost a
single call pays. The matrices are the ones `cargo bench --bench lors` writes to target/lors_bench/
(run that first); the numpy figures are benches/lors_numpy.py's, timed right after.

Usage: python benches/lors_cold.py [calls]   (from the repository root; needs numpy and a
release build: cargo build --release)
"""
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from lors_numpy import SIZES, timed  # noqa: E402

LAMBDA, TOL = 2.1, 1e-9


def main():
    calls = int(sys.argv[1]) if len(sys.argv) > 1 else 9
    print(f"size       cold solve_ms median (min-max of {calls})   numpy ms   ratio (median, worst)   objective placerec / numpy")
    for d, s in SIZES:
        path = Path("target/lors_bench") / f"X_{d}x{s}.npy"
        runs = []
        for _ in range(calls):
            out = subprocess.run(
                ["target/release/placerec", "lors", "--input", str(path), "--lambda", str(LAMBDA), "--gamma", "0.9"],
                check=True, capture_output=True, text=True,
            ).stdout
            runs.append(json.loads(out))
        ms = [r["solve_ms"] for r in runs]
        reference, f_numpy, _ = timed(path, LAMBDA, TOL)
        median = statistics.median(ms)
        print(f"{d}x{s:<8} {median:8.3f} ({min(ms):.3f}-{max(ms):.3f})            {reference:8.3f}   "
              f"{reference / median:5.1f}x, {reference / max(ms):5.1f}x        "
              f"{runs[0]['objective']:.12f} / {f_numpy:.12f}")


if __name__ == "__main__":
    main()
