#!/usr/bin/env python3
"""The learner issue's 100k-step targets at the trainer's defaults, checked from the
published runs of plans/defaults-100k.toml (result.json, metrics.csv):
- per run: each evaluation's 20-episode mean, its worst episode over the mean;
- the no-swing test: after 50k steps, the lowest 3-episode training evaluation over the best
  so far (the target: >= 0.6);
- the diagnostics after 50k steps (means over the logged rows): imagined over real reward
  per step, actor entropy, the return scale;
- train_seconds (the run's wall clock, one thread, with whatever ran beside it).
Usage: results/defaults-100k/table.py [RUNS_DIR] (default: results/defaults-100k/runs)."""
import csv, json, pathlib, statistics, sys

runs = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else pathlib.Path(__file__).parent / "runs")
print("| run | evaluated on | mean (20 episodes) | worst episode / mean | lowest eval after 50k / best so far | imagined / real reward | actor entropy | return scale | train minutes |")
print("|---|---|---|---|---|---|---|---|---|")
for f in sorted(runs.glob("*/result.json")):
    r = json.loads(f.read_text())
    rows = list(csv.DictReader((f.parent / "metrics.csv").open()))
    best, lowest = float("-inf"), None
    for row in rows:
        if not row["eval_return"]:
            continue
        ret = float(row["eval_return"])
        if int(row["env_steps"]) > 50_000 and best > 0:
            lowest = min(lowest, ret / best) if lowest is not None else ret / best
        best = max(best, ret)
    late = [row for row in rows if int(row["env_steps"]) > 50_000]
    mean = lambda k: statistics.mean(float(row[k]) for row in late if row[k]) if late else float("nan")
    swing = f"{lowest:.2f}" if lowest is not None else "-"
    for e in r["evals"]:
        worst = min(e["returns"]) / e["mean_return"]
        print(
            f"| `{r['id']}` | {e['delay']} | {e['mean_return']:.1f} +- {e['ci95']:.1f} | {worst:.2f} | {swing} "
            f"| {mean('imag_real_ratio'):.2f} | {mean('actor_entropy'):.2f} | {mean('return_scale'):.1f} "
            f"| {r['train_seconds'] / 60:.0f} |"
        )
