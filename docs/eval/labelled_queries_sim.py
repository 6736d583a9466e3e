#!/usr/bin/env python3
"""What labelling N queries of a new condition would buy the calibration (a measuring aid).

Reads the service row of committed `placerec eval` runs (results.json, key `service`), rebuilds
each query's (confidence, right) pair from its reliability bin (every query of a bin at the bin's
mean confidence; so this is an approximation of the per-query data, which results.json does not
keep), and simulates a recalibration from N labelled queries of the query condition: a logistic
fit of P(right) on logit(confidence), with a Gaussian prior of strength PRIOR pulling it to the
identity (the map's own curve). Reports the ECE (10 bins) of the remaining queries, median and
90th percentile over 300 random draws of the N.

Usage: /tmp/cvref/bin/python docs/eval/labelled_queries_sim.py docs/eval/quality-synth-*/results.json
(needs numpy; .ci/run does not run it).
"""
import json
import sys

import numpy as np

BINS = 10
DRAWS = 300
PRIOR = 1.0


def ece(conf, right):
    idx = np.minimum((conf * BINS).astype(int), BINS - 1)
    total = 0.0
    for b in range(BINS):
        m = idx == b
        if m.any():
            total += m.sum() / len(conf) * abs(conf[m].mean() - right[m].mean())
    return total


def logit(p):
    p = np.clip(p, 1e-3, 1 - 1e-3)
    return np.log(p / (1 - p))


def fit(x, y):
    """MAP logistic regression y ~ sigmoid(a x + b), prior (a - 1)^2 + b^2 times PRIOR / 2."""
    a, b = 1.0, 0.0
    for _ in range(50):
        p = 1 / (1 + np.exp(-(a * x + b)))
        w = p * (1 - p)
        grad = np.array([((p - y) * x).sum() + PRIOR * (a - 1), (p - y).sum() + PRIOR * b])
        hess = np.array([[(w * x * x).sum() + PRIOR, (w * x).sum()], [(w * x).sum(), w.sum() + PRIOR]])
        da, db = np.linalg.solve(hess, grad)
        a, b = a - da, b - db
    return a, b


def main(paths):
    rng = np.random.default_rng(0)
    print("| run | ECE today | N = 20: median / p90 | N = 40 | N = 80 |")
    print("|---|---:|---|---|---|")
    for path in paths:
        doc = json.load(open(path))
        service = doc["service"]
        if not service["calibrated"]:
            continue
        conf, right = [], []
        for b in service["reliability"]:
            n = b["count"]
            k = round(b["accuracy"] * n)
            conf += [b["mean_confidence"]] * n
            right += [1.0] * k + [0.0] * (n - k)
        conf, right = np.array(conf), np.array(right)
        cells = []
        for n in (20, 40, 80):
            errors = []
            for _ in range(DRAWS):
                order = rng.permutation(len(conf))
                labelled, rest = order[:n], order[n:]
                a, b = fit(logit(conf[labelled]), right[labelled])
                recalibrated = 1 / (1 + np.exp(-(a * logit(conf[rest]) + b)))
                errors.append(ece(recalibrated, right[rest]))
            cells.append(f"{np.median(errors):.3f} / {np.quantile(errors, 0.9):.3f}")
        name = path.split("/")[-2]
        print(f"| {name} | {ece(conf, right):.3f} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
