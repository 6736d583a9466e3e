#!/usr/bin/env python3
"""Prints the recognition-quality summary table of docs/eval/README.md from quality-*/results.json.

Usage: python3 docs/eval/quality_table.py docs/eval/quality-*/results.json
"""
import json
import sys


def row(path):
    r = json.load(open(path))
    methods = r["methods"]
    service = next(m for m in methods if m["family"] == "service")
    others = [m for m in methods if m["family"] in ("lors", "single", "all")]
    best_r1 = max(others, key=lambda m: m["metrics"]["recall_at_1"])
    best_auc = max(others, key=lambda m: m["metrics"]["pr_auc"])
    concat = None
    if r.get("study"):
        concat = next(
            (s for s in r["study"]["rows"] if s["name"] == "concatenation, all, max cosine"), None
        )
    o = r["options"]
    s = r["service"]
    name = f"{o['dataset'].rstrip('/').split('/')[-1]} {','.join(o['train'])} -> {o['query']}, f = {o['seq_len']}"
    m = service["metrics"]
    cells = [
        name,
        f"{m['recall_at_1']:.3f}",
        f"{best_r1['metrics']['recall_at_1']:.3f} ({best_r1['name']})",
        f"{m['pr_auc']:.3f}",
        f"{best_auc['metrics']['pr_auc']:.3f} ({best_auc['name']})",
        f"{concat['metrics']['recall_at_1']:.3f}" if concat else "-",
        f"{service['kept_percent']:.0f}%",
        f"{s['ece']:.3f} ({'calibrated' if s['calibrated'] else 'fallback'})",
        f"{s['precision_at_acceptance']:.3f} / {s['target_precision']:.2f} = {s['precision_over_target']:.2f}",
        f"{s['recall_at_acceptance']:.3f}",
    ]
    return "| " + " | ".join(cells) + " |"


print(
    "| run | service R@1 | best other template row R@1 | service PR-AUC | best other PR-AUC | concatenation R@1 "
    "| service kept | service ECE | precision at acceptance / target | recall at acceptance |"
)
print("|---|---:|---|---:|---|---:|---:|---|---|---:|")
for path in sys.argv[1:]:
    print(row(path))
