"""Colour decode against luma-only decode (`--gray-decode`) on the same JPEG copies, per run and
method: python3 compare.py RUN... from this folder (each RUN has RUN-colour/ and RUN-gray/).
`python3 compare.py --pair A B RUN...` compares RUN-A/ against RUN-B/ instead."""
import json, sys
rows = []
args = sys.argv[1:]
first, second = "colour", "gray"
if args[:1] == ["--pair"]:
    first, second, args = args[1], args[2], args[3:]
label = {"gray": "luma"}.get(second, second)
print(f"| run | method | R@1 {first} | R@1 {label} | Δ R@1 | PR-AUC {first} | PR-AUC {label} | Δ PR-AUC |")
print("|---|---|---:|---:|---:|---:|---:|---:|")
worst = 0
for run in args:
    a = json.load(open(f"{run}-{first}/results.json"))
    b = json.load(open(f"{run}-{second}/results.json"))
    bm = {m['name']: m for m in b['methods']}
    for m in a['methods']:
        n = bm.get(m['name'])
        if n is None or 'metrics' not in m: continue
        r1a, r1b = m['metrics']['recall_at_1'], n['metrics']['recall_at_1']
        pa, pb = m['metrics']['pr_auc'], n['metrics']['pr_auc']
        worst = max(worst, abs(r1b - r1a))
        name = m['name'].split(' (')[0] if m['family'] == 'service' else m['name']
        print(f"| {run} | {name} | {r1a:.3f} | {r1b:.3f} | {r1b-r1a:+.3f} | {pa:.3f} | {pb:.3f} | {pb-pa:+.3f} |")
print(f"\nlargest |Δ R@1|: {worst:.3f}")
