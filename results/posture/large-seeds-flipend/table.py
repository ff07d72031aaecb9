#!/usr/bin/env python3
"""The larger model's seeds 0-2 at 100k steps, plain (results/large-int8, results/large-seeds)
and with a posture remedy (by default this folder, training episodes terminated after 50 ticks
upside down; or the results folders given, e.g. results/posture/large-seeds-flipend10), or more plain
seeds (results/large-seeds-more): the final
blob's 20-episode evaluations from the published result.json files, and each run's
10-episode evaluations during training (run from the repository root)."""
import csv, glob, json, os, sys

MOSTLY = 0.5  # firmware_sim::summary::MOSTLY_UPSIDE_DOWN
RUN = "half-cheetah.da.uniform-0-10.large"
runs = [("plain", 0, f"results/large-int8/runs/{RUN}.s0"),
        ("plain", 1, f"results/large-seeds/runs/{RUN}.s1"),
        ("plain", 2, f"results/large-seeds/runs/{RUN}.s2")]
for folder in sys.argv[1:] or ["results/posture/large-seeds-flipend"]:
    for d in sorted(glob.glob(f"{folder}/runs/{RUN}.*s*")):
        # The run id's options between the model and the seed name the cell (flipend10, ...);
        # a run id without options is a plain run (results/large-seeds-more).
        cell, seed = ("plain." + os.path.basename(d)[len(RUN) + 1:]).rsplit(".s", 1)
        # A gated run started at attempt K (`.fromK`) is the gated run after K restarts: the
        # same cell.
        cell = cell.removeprefix("plain.").split(".from")[0]
        if seed.isdigit() and (cell, int(seed)) not in [(c, s) for c, s, _ in runs]:
            runs.append((cell, int(seed), d))
print("| cell | seed | U{0,10}, 20 episodes | worst / mean | upside down | CAN preset, 20 episodes | worst / mean | upside down | train minutes |")
print("|---|---|---|---|---|---|---|---|---|")
means, curves, restarts = {}, [], []
for cell, seed, d in runs:
    try:
        r = json.load(open(f"{d}/result.json"))
        metrics = list(csv.DictReader(open(f"{d}/metrics.csv")))
    except FileNotFoundError:
        continue
    cells = []
    for e in r["evals"]:
        rs, m, ud = e["returns"], e["mean_return"], e.get("upside_down")
        down = f"{sum(u > MOSTLY for u in ud)} of {len(ud)}" if ud else "not measured"
        cells.append(f"{m:.1f} +- {e['ci95']:.1f} | {min(rs) / m:.2f} | {down}")
    means.setdefault(cell, []).append(r["evals"][0]["mean_return"])
    # A run the posture gate restarted is its last attempt (`restarts` in result.json).
    ended = r.get("restarts", [])
    attempt = r.get("restart_first_attempt", 0) + len(ended)
    at = f" (attempt {attempt})" if attempt else ""
    print(f"| {cell} | {seed}{at} | {cells[0]} | {cells[1]} | {r['train_seconds'] / 60:.0f} |")
    for x in ended:
        restarts.append(f"- {cell} seed {seed}: attempt {x['attempt']} (seed {x['seed']}) ended at "
                        f"{x['env_steps'] // 1000}k, its last evaluation {x['eval_return']:.0f}, "
                        f"{x['upside_down']:.2f} of the gate's evaluation ticks upside down")
    curve = ", ".join(f"{int(x['env_steps']) // 1000}k {float(x['eval_return']):.0f}"
                      for x in metrics if x["eval_return"])
    curves.append(f"- {cell} seed {seed}: {curve}")
print()
for cell, ms in means.items():
    if len(ms) > 1:
        print(f"{cell}: worst / best seed under U{{0,10}} {min(ms) / max(ms):.2f}, mean over seeds {sum(ms) / len(ms):.1f}.")
if restarts:
    print("\nAttempts the posture gate ended (their metrics in attempt-K/metrics.csv):")
    print("\n".join(restarts))
print("\nEvaluations during training (10 episodes, U{0,10}):")
print("\n".join(curves))
