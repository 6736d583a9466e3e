#!/usr/bin/env python3
"""Second-stage rows of `placerec eval --rerank ...` runs, against the first stage they re-rank.

Usage: python3 docs/eval/rerank_table.py RESULTS.json [...]
Prints, per run, the "all templates" row (the first stage) and every row of family "halge"
(later "hierarchical"): R@1, R@5, PR-AUC, max F1, R@100%P, the second stage's time per query
and its bytes per place beside the first stage's.
"""
import json
import sys


def main(paths):
    print("| run | row | R@1 | R@5 | PR-AUC | max F1 | R@100%P | 2nd stage p50 (us) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for path in paths:
        report = json.load(open(path))
        opts = report["options"]
        run = "{} -> {} f={}".format(
            "nordland" if "nordland" in opts["dataset"] else "synth",
            opts["query"],
            opts["seq_len"],
        )
        for m in report["methods"]:
            if m["family"] not in ("all", "halge", "hierarchical"):
                continue
            x = m["metrics"]
            second = "" if m["family"] == "all" else "{:.0f}".format(m["latency"]["p50_us"])
            print(
                "| {} | {} | {:.3f} | {:.3f} | {:.3f} | {:.3f} | {:.3f} | {} |".format(
                    run,
                    m["name"],
                    x["recall_at_1"],
                    x["recall_at_5"],
                    x["pr_auc"],
                    x["max_f1"],
                    x["recall_at_100_precision"],
                    second,
                )
            )


if __name__ == "__main__":
    main(sys.argv[1:])
