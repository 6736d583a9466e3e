#!/usr/bin/env python3
"""Prints the markdown tables of loadtest/README.md from the results-*.json files given.

Usage: python3 loadtest/tables.py loadtest/results-10000-f3-c2.json [FILE[=SETTINGS LABEL] ...]
       python3 loadtest/tables.py --rerank FILE ...   (the second-stage table: one row per rerank mode)
"""
import json
import sys


def fmt(x, digits=1):
    return f"{x:,.{digits}f}"


def main(paths):
    idle_rows, mixed_rows = [], []
    for arg in paths:
        # `FILE=LABEL` names the settings column by hand (for runs older than `--set`).
        path, _, forced = arg.partition("=")
        d = json.load(open(path))
        phases = {p["name"]: p for p in d["phases"]}
        sets = d["args"].get("settings", [])
        label = f"{d['places']:,}"
        cfg = forced or ", ".join(f"{k}={v}" for k, v in sets) or "defaults"
        i = phases["idle"]
        idle_rows.append(
            f"| {label} | {d['frames_per_scene']} | {i['concurrency']} | {cfg} | {d['index_bytes'] / 1e6:,.0f} "
            f"| {fmt(d['train_s'])} | {fmt(i['queries_per_s'])} | {fmt(i['latency_ms']['p50'])} "
            f"| {fmt(i['latency_ms']['p95'])} | {fmt(i['latency_ms']['p99'])} | {i['errors']} "
            f"| {i['accuracy']:.3f} ({i['top1_accuracy']:.3f}) | {fmt(i['server_decode_ms']['p50'])} / "
            f"{fmt(i['server_match_ms']['p50'])} | {i['load_average'][0]:.2f} |"
        )
        if "retrain" in phases:
            r, m = phases["retrain"], d["mixed"]
            mixed_rows.append(
                f"| {label} | {d['frames_per_scene']} | {cfg} | {fmt(r['queries_per_s'])} | {fmt(r['latency_ms']['p50'])} "
                f"| {fmt(r['latency_ms']['p99'])} | **{m['p99_ratio']:.2f}** | {r['errors']} "
                f"| {m['retrain_jobs_finished']} | {m['places_trained_in_phase']:,} | {m['uploads_ok']} / {m['uploads_failed']} "
                f"| {r['load_average'][0]:.2f} |"
            )
    print("| places | f | conc. | settings | index MB | train s | idle q/s | p50 | p95 | p99 | errors "
          "| accuracy (top-1) | server decode / match p50 | load avg |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(idle_rows))
    print()
    print("| places | f | settings | q/s | p50 | p99 | p99 / idle p99 | errors | retrains finished in the phase "
          "| places trained | uploads ok / failed | load avg |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(mixed_rows))


def rerank_table(paths):
    print("| rerank | train s | of which re-rank phase s | places without a model | bytes per place | idle q/s "
          "| p50 | p99 | rerank ms p50 / p99 | answers re-ranked | accuracy (top-1) | p99 during retrain / idle "
          "| errors |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for path in paths:
        d = json.load(open(path))
        i = {p["name"]: p for p in d["phases"]}["idle"]
        mode = dict(d["args"].get("settings", [])).get("matching.rerank", "none")
        selected = [m for m in d.get("rerank_stats") or [] if m.get("selected")]
        per_place = selected[0]["bytes_per_place"] if selected and mode != "none" else 0
        counts = i.get("rerank_counts", {})
        reranked = sum(v for k, v in counts.items() if k != "none")
        answered = sum(counts.values())
        print(
            f"| {mode} | {fmt(d['train_s'])} | {fmt(d.get('rerank_phase_s', 0.0))} | {d.get('rerank_without_model', 0):,} "
            f"| {per_place:,} | {fmt(i['queries_per_s'])} | {fmt(i['latency_ms']['p50'])} | {fmt(i['latency_ms']['p99'])} "
            f"| {fmt(i['server_rerank_ms']['p50'], 2)} / {fmt(i['server_rerank_ms']['p99'], 2)} | {reranked:,} of {answered:,} "
            f"| {i['accuracy']:.3f} ({i['top1_accuracy']:.3f}) | {d['mixed']['p99_ratio']:.2f} | {i['errors']} |"
        )


if __name__ == "__main__":
    if sys.argv[1:2] == ["--rerank"]:
        rerank_table(sys.argv[2:])
    else:
        main(sys.argv[1:])
