#!/usr/bin/env python3
"""The larger model's seeds 0-2 at 100k steps: 20-episode evaluations from the published result.json files (run from the repository root)."""
import json, glob, sys
rows = []
for path, label in [("results/large-int8/runs/half-cheetah.da.uniform-0-10.large.s0/result.json", "0 (`results/large-int8/`)")] + \
        [(f"results/large-seeds/runs/half-cheetah.da.uniform-0-10.large.s{s}/result.json", str(s)) for s in (1, 2)]:
    try:
        r = json.load(open(path))
    except FileNotFoundError:
        continue
    cells = []
    for e in r["evals"]:
        rs = e["returns"]
        m = e["mean_return"]
        ud = e.get("upside_down")
        down = f"{sum(u > 0.5 for u in ud)} of {len(ud)}" if ud else "not measured"
        cells.append(f"{m:.1f} +- {e['ci95']:.1f} | {min(rs)/m:.2f} | {down}")
    rows.append((label, r, cells))
print("| seed | U{0,10}, 20 episodes | worst episode / mean | episodes upside down | CAN preset, 20 episodes | worst episode / mean | episodes upside down | train minutes |")
print("|---|---|---|---|---|---|---|---|")
means = []
for label, r, cells in rows:
    means.append(r["evals"][0]["mean_return"])
    print(f"| {label} | {cells[0]} | {cells[1]} | {r['train_seconds']/60:.0f} |")
if len(means) > 1:
    print(f"\nWorst / best seed under U{{0,10}}: {min(means)/max(means):.2f}; mean over seeds {sum(means)/len(means):.1f}.")
