#!/usr/bin/env python3
"""Prints the pre-normalisation table of docs/eval/README.md from the A/B runs at the end of run_all.sh.

Usage: python3 docs/eval/prenormalise_table.py /tmp/ab
"""
import json
import sys

RUNS = [
    ("nordland-f1", "Nordland summer -> winter, f = 1"),
    ("nordland-f5", "Nordland summer -> winter, f = 5"),
    ("synth-fog-f1", "synthetic -> fog, f = 1"),
    ("synth-fog-f3", "synthetic -> fog, f = 3"),
    ("synth-dusk-f1", "synthetic -> dusk, f = 1"),
    ("synth-dusk-f3", "synthetic -> dusk, f = 3"),
]


def load(folder, run, variant):
    r = json.load(open(f"{folder}/{run}-{variant}/results.json"))
    service = next(m for m in r["methods"] if m["family"] == "service")
    everything = next(m for m in r["methods"] if m["name"] == "all templates")
    return service["metrics"], everything["metrics"], r["service"]


folder = sys.argv[1] if len(sys.argv) > 1 else "/tmp/ab"
print(
    "| protocol | service R@1 none -> clahe | service PR-AUC none -> clahe | all templates R@1 "
    "| all templates PR-AUC | service recall at acceptance | service precision at acceptance |"
)
print("|---|---|---|---|---|---|---|")
for run, label in RUNS:
    (sn, an, cn), (sc, ac, cc) = load(folder, run, "none"), load(folder, run, "clahe")
    print(
        f"| {label} | {sn['recall_at_1']:.3f} -> **{sc['recall_at_1']:.3f}** "
        f"| {sn['pr_auc']:.3f} -> **{sc['pr_auc']:.3f}** "
        f"| {an['recall_at_1']:.3f} -> {ac['recall_at_1']:.3f} | {an['pr_auc']:.3f} -> {ac['pr_auc']:.3f} "
        f"| {cn['recall_at_acceptance']:.3f} -> {cc['recall_at_acceptance']:.3f} "
        f"| {cn['precision_at_acceptance']:.3f} -> {cc['precision_at_acceptance']:.3f} |"
    )
