#!/usr/bin/env python3
"""Prints the map-normalisation table of docs/eval/README.md from the study of quality-*/results.json:
HOG alone, hub-corrected (k = 10), over all templates and over LORS's 75% (gamma 0.7), for raw frames,
mean-centred, whitened and within-place whitened ones (R@1 / PR-AUC).

Usage: python3 docs/eval/normalisation_table.py docs/eval/quality-*/results.json
"""
import json
import sys

NORMALISATIONS = [("", "raw"), (", centered", "centred"), (", whitened", "whitened"),
                  (", within-place whitened", "within-place whitened")]


def cell(rows, name):
    row = rows.get(name)
    if row is None:
        return "-"
    m = row["metrics"]
    return f"{m['recall_at_1']:.3f} / {m['pr_auc']:.3f}"


header = ["run"]
for _, label in NORMALISATIONS:
    header += [f"{label}, all", f"{label}, LORS 75%"]
print("| " + " | ".join(header) + " |")
print("|---|" + "---|" * (len(header) - 1))
for path in sys.argv[1:]:
    r = json.load(open(path))
    rows = {s["name"]: s for s in r["study"]["rows"]}
    o = r["options"]
    cells = [f"{o['dataset'].rstrip('/').split('/')[-1]} -> {o['query']}, f = {o['seq_len']}"]
    for suffix, _ in NORMALISATIONS:
        cells.append(cell(rows, f"hog alone{suffix}, all, hub-corrected k=10"))
        cells.append(cell(rows, f"hog alone{suffix}, lors gamma=0.7, hub-corrected k=10"))
    print("| " + " | ".join(cells) + " |")
