#!/usr/bin/env python3
"""The learner ablation's table (README, issue 19) from the published runs: per preset, the
20-episode mean of each seed's final blob (and of its first 10 episodes, which equal the
evidence sweep's 10-episode evaluations), the mean and std over seeds, worst / best seed.
Usage: results/learner/table.py [RUNS_DIR] (default: results/learner/runs)."""
import json, pathlib, statistics, sys

runs = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent / "runs")
order = ["legacy", "dv3", "heads", "critic", "actor", "dv3-lr", "dv3-repval"]
by = {}
for f in sorted(runs.glob("*/result.json")):
    r = json.loads(f.read_text())
    e = r["evals"][0]
    by.setdefault(r.get("learner", "legacy"), []).append((r["seed"], e["mean_return"], statistics.mean(e["returns"][:10])))
print("| preset | seeds done | mean over seeds (20 episodes) | std over seeds | per seed: 20 episodes (first 10) | worst / best seed |")
print("|---|---|---|---|---|---|")
for p in order:
    rows = sorted(by.get(p, []))
    if not rows:
        print(f"| `{p}` | 0/3 | - | - | - | - |")
        continue
    means = [m for _, m, _ in rows]
    std = f"{statistics.stdev(means):.1f}" if len(means) > 1 else "-"
    ratio = f"{min(means) / max(means):.2f}" if len(means) > 1 else "-"
    seeds = ", ".join(f"s{s} {m:.0f} ({t:.0f})" for s, m, t in rows)
    print(f"| `{p}` | {len(rows)}/3 | {statistics.mean(means):.1f} | {std} | {seeds} | {ratio} |")
