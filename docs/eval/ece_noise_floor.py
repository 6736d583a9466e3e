#!/usr/bin/env python3
"""The ECE a perfectly calibrated confidence would show on a run's own queries (a measuring aid).

ECE over a finite set of queries is never 0, even for a confidence that is exactly P(right): each
bin's accuracy is a sample. For each run (results.json of `placerec eval`, key `service`) this
takes the queries' confidences (each at its reliability bin's mean confidence, as results.json
keeps bins, not queries), draws right/wrong as Bernoulli(confidence), and reports the ECE (10
bins) over 2,000 draws: mean and 90th percentile. Then the same for N queries drawn from that
confidence distribution (default 200, the size of the real held-out route in issue 7). Last, the
same for 20 and 100 confidences spread uniformly over [0, 1] and over [0.7, 1] (the sample counts
of the calibration's transfer check).

Usage: python3 docs/eval/ece_noise_floor.py [--queries N] docs/eval/quality-synth-*/results.json
(standard library only).
"""
import json
import random
import sys

BINS = 10
DRAWS = 2000


def ece(conf, right):
    bins = [[] for _ in range(BINS)]
    for c, r in zip(conf, right):
        bins[min(int(c * BINS), BINS - 1)].append((c, r))
    total = len(conf)
    return sum(
        len(b) / total * abs(sum(c for c, _ in b) / len(b) - sum(r for _, r in b) / len(b))
        for b in bins
        if b
    )


def floor(conf, rng):
    draws = sorted(ece(conf, [rng.random() < c for c in conf]) for _ in range(DRAWS))
    return sum(draws) / DRAWS, draws[int(0.9 * DRAWS)]


def main(argv):
    queries = 200
    if argv[:1] == ["--queries"]:
        queries, argv = int(argv[1]), argv[2:]
    rng = random.Random(0)
    print(f"| run | queries | measured ECE | perfect calibration: mean / p90 | at {queries} queries: mean / p90 |")
    print("|---|---:|---:|---|---|")
    for path in argv:
        service = json.load(open(path))["service"]
        conf = []
        for b in service["reliability"]:
            conf += [b["mean_confidence"]] * b["count"]
        mean, p90 = floor(conf, rng)
        sub_mean, sub_p90 = floor([rng.choice(conf) for _ in range(queries)], rng)
        name = path.split("/")[-2]
        print(
            f"| {name} | {len(conf)} | {service['ece']:.3f} | {mean:.3f} / {p90:.3f} | "
            f"{sub_mean:.3f} / {sub_p90:.3f} |"
        )
    print()
    print("| samples | confidences | perfect calibration: mean / p90 |")
    print("|---:|---|---|")
    for n in (20, 100):
        for lo in (0.0, 0.7):
            mean, p90 = floor([lo + (1 - lo) * rng.random() for _ in range(n)], rng)
            print(f"| {n} | uniform on [{lo}, 1] | {mean:.3f} / {p90:.3f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
