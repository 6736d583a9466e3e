"""numpy baseline for benches/lors.rs: the LORS paper's Algorithm 1 (Gram form, eps-smoothed),
timed on the matrices the Rust bench wrote (X_<d>x<s>.npy, float32), converted to float64 before
timing (the time covers Gram + solve, like the Rust figures).

Usage: python3 benches/lors_numpy.py <dir> <lambda> <tol>
"""
import statistics
import sys
import time
from pathlib import Path

import numpy as np


def algorithm1(X, lam, tol, eps=1e-10, max_iter=2000):
    G = X.T @ X
    s = G.shape[0]
    eye = np.eye(s)

    def objective(W):
        R = W - eye
        return max(float(np.sum(R * (G @ R))), 0.0) + lam * float(np.linalg.norm(W, axis=1).sum())

    W = np.linalg.solve(G + eps * eye, G)
    f = objective(W)
    iterations = 0
    while iterations < max_iter:
        d = lam / (2.0 * np.linalg.norm(W, axis=1) + eps)
        W = np.linalg.solve(G + np.diag(d), G)
        iterations += 1
        f_new = objective(W)
        stop = f - f_new <= tol * abs(f)
        f = f_new
        if stop:
            break
    return W, f, iterations


SIZES = [(4096, 5), (4096, 20), (40000, 10), (4096, 50)]


def timed(path, lam, tol):
    """Median ms of Algorithm 1 on the .npy at `path` (at least 5 runs, up to 2 s), with its
    objective and iteration count."""
    X = np.load(path).astype(np.float64)
    times = []
    start = time.perf_counter()
    while len(times) < 5 or (time.perf_counter() - start < 2.0 and len(times) < 500):
        t0 = time.perf_counter()
        _, f, iterations = algorithm1(X, lam, tol)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3, f, iterations


def main():
    directory, lam, tol = Path(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    print(f"numpy {np.__version__}, lambda {lam}, tol {tol:g}, float64, default BLAS threads")
    print("size        median ms   iterations  objective")
    for d, s in SIZES:
        path = directory / f"X_{d}x{s}.npy"
        if not path.exists():
            print(f"{d}x{s}: missing {path}")
            continue
        ms, f, iterations = timed(path, lam, tol)
        print(f"{d}x{s:<8} {ms:9.3f}   {iterations:10d}  {f:.15f}")


if __name__ == "__main__":
    main()
