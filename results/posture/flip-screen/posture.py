#!/usr/bin/env python3
"""The flip screens' posture table (issue 31), from the published runs (run from the repository root).

    python3 results/posture/flip-screen/posture.py [RESULTS_DIR ...]   # default results/posture/flip-screen

For each published run: its final blob's evaluation (the plan's episodes, seed 100) with how
many episodes ran mostly upside down (> 0.5 of their ticks, firmware-sim's
summary::MOSTLY_UPSIDE_DOWN), the periodic evaluations' share of ticks upside down, and its
training episodes over the last 10k steps: how many, how many were cut short (fewer ticks than
the task's 1000: the `flipcut` cell's truncation, the `flipend` cell's termination) and their share of ticks upside down.
"""
import csv, glob, json, os, sys

MOSTLY = 0.5  # firmware_sim::summary::MOSTLY_UPSIDE_DOWN
rows = []
dirs = sys.argv[1:] or ["results/posture/flip-screen"]
for d in sorted(d for top in dirs for d in glob.glob(f"{top}/runs/*")):
    rid = os.path.basename(d)
    try:
        result = json.load(open(f"{d}/result.json"))
        metrics = list(csv.DictReader(open(f"{d}/metrics.csv")))
    except FileNotFoundError:
        continue
    seed = result["seed"]
    cell = "da"
    if result.get("truncate_upside_down"):
        cell += "+flipcut%d" % result["truncate_upside_down"]
    if result.get("terminate_upside_down"):
        cell += "+flipend%d" % result["terminate_upside_down"]
    if result.get("upside_down_penalty"):
        cell += "+flippen%g" % result["upside_down_penalty"]
    if result.get("upright_reward"):
        cell += "+upright%g" % result["upright_reward"]
    if result.get("upside_down_until"):
        cell += "+until%d" % result["upside_down_until"]
    steps = result["env_steps"]
    ev = result["evals"][0] if result["evals"] else None
    final = "not evaluated"
    if ev:
        ud = ev.get("upside_down") or []
        final = f"{ev['mean_return']:.1f} ({sum(u > MOSTLY for u in ud)} of {len(ud)})"
    periodic = " / ".join(
        f"{int(m['env_steps']) // 1000}k {float(m['eval_upside_down']):.2f}"
        for m in metrics if m["eval_upside_down"]
    )
    prev, late = 0, []
    for m in metrics:
        n = int(m["env_steps"]) - prev
        prev = int(m["env_steps"])
        if int(m["env_steps"]) > steps - 10000 and m["train_upside_down"]:
            late.append((n, float(m["train_upside_down"])))
    ticks = sum(n for n, _ in late)
    share = sum(n * u for n, u in late) / ticks if ticks else float("nan")
    cut = sum(n < 1000 for n, _ in late)
    rows.append((seed, cell, steps, final, periodic, len(late), cut, share))
print("| seed | cell | steps | final blob (episodes mostly upside down) | evaluations' share of ticks upside down | training episodes, last 10k steps | of them cut | their ticks upside down |")
print("|---|---|---|---|---|---|---|---|")
for seed, cell, steps, final, periodic, n, cut, share in sorted(rows, key=lambda r: (r[1], r[0])):
    print(f"| {seed} | {cell} | {steps // 1000}k | {final} | {periodic} | {n} | {cut} | {share:.2f} |")
