"""Prints the f32 and int8 rows of paired `placerec eval --exact-rows` runs side by side.

Run from docs/eval/exact-rows: `python3 compare.py nordland-f1 nordland-f5 synth-fog-f1 synth-winter-f3`.
"""
import json, sys
def rows(d):
    out = {}
    for m in d['methods']:
        if m['family'] in ('seqslam', 'service'): continue
        out[m['name']] = m['metrics']
    for m in d['two_stage'].get('single_frame_exact', []):
        out[m['name']] = m['metrics']
    for r in d['two_stage'].get('rows', []):
        out[r['name']] = r['metrics']
    return out
worst = {}
for pair in sys.argv[1:]:
    a = json.load(open(f'{pair}-f32/results.json')); b = json.load(open(f'{pair}-int8/results.json'))
    ra, rb = rows(a), rows(b)
    print(f'\n{pair}\n| row | R@1 f32 | R@1 int8 | delta | PR-AUC f32 | int8 | R@100%P f32 | int8 |\n|---|---|---|---|---|---|---|---|')
    for name in ra:
        x, y = ra[name], rb[name]
        d = y['recall_at_1'] - x['recall_at_1']
        worst[pair] = min(worst.get(pair, 0), d)
        print(f"| {name} | {x['recall_at_1']:.3f} | {y['recall_at_1']:.3f} | {d:+.3f} | {x['pr_auc']:.3f} | {y['pr_auc']:.3f} | {x['recall_at_100_precision']:.3f} | {y['recall_at_100_precision']:.3f} |")
print('\nworst R@1 delta per run:', {k: round(v, 4) for k, v in worst.items()})
