#!/usr/bin/env python3
"""Prints the open-set table of docs/eval/README.md from the service rows' open_set reports.

Usage: python3 docs/eval/open_set_table.py docs/eval/open-set-*/results.json
"""
import json
import sys


def row(path):
    r = json.load(open(path))
    o = r["options"]
    s = r["service"]
    open_set = s["open_set"]
    name = f"{o['dataset'].rstrip('/').split('/')[-1]} {','.join(o['train'])} -> {o['query']}, f = {o['seq_len']}"
    confidence = "calibrated" if s["calibrated"] else "heuristic"
    return [
        name,
        confidence,
        f"{open_set['mapped_accepted_right']} / {open_set['mapped_accepted']} of {open_set['mapped_places']}",
        f"{open_set['unmapped_accepted']} of {open_set['unmapped_queries']}",
        f"{open_set['false_accept_rate']:.3f}",
        f"{open_set['precision_at_acceptance']:.3f}",
        f"{open_set['unmapped_share']:.3f}",
        f"{open_set['ece']:.3f}",
    ]


print(
    "| run | confidence | mapped: right / accepted of queries | unmapped: accepted of queries "
    "| false-accept rate | precision over the stream | unmapped share | ECE over the stream |"
)
print("|---|---|---:|---:|---:|---:|---:|---:|")
for path in sys.argv[1:]:
    print("| " + " | ".join(row(path)) + " |")
