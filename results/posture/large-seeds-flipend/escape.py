#!/usr/bin/env python3
"""Why a termination upside down slows the seeds that need no remedy: the training episodes of
the first 30k steps of the runs that end them as terminations (`train --terminate-upside-down
T`), from their metrics.csv (one row per training episode), per 5k steps: how many ended early
(terminated: shorter than the task's 1,000 ticks) and their mean return, against the whole
episodes of the same 5k. Run from the repository root:

    python3 results/posture/large-seeds-flipend/escape.py results/posture/flipend10-screen results/posture/large-seeds-flipend

While the policy collects negative rewards, an episode that ends is worth more than one that
goes on; with a termination and no reward for staying upright, turning over fast is then the
better return, and the runs learn it."""
import csv, glob, os, sys

UNTIL, WINDOW = 30000, 5000


def mean(xs):
    return f"{sum(xs) / len(xs):.0f}" if xs else "-"


print("| run | " + " | ".join(f"{k // 1000}-{(k + WINDOW) // 1000}k" for k in range(0, UNTIL, WINDOW)) + " |")
print("|---|" + "---|" * (UNTIL // WINDOW))
for folder in sys.argv[1:]:
    for d in sorted(glob.glob(f"{folder}/runs/*.flipend*")):
        try:
            rows = list(csv.DictReader(open(f"{d}/metrics.csv")))
        except FileNotFoundError:
            continue
        windows = [([], []) for _ in range(UNTIL // WINDOW)]
        prev = 0
        for r in rows:
            step = int(r["env_steps"])
            if step > UNTIL:
                break
            length, prev = step - prev, step
            windows[(step - 1) // WINDOW][0 if length < 1000 else 1].append(float(r["train_return"]))
        cells = [f"{len(e)} ({mean(e)}) / {len(w)} ({mean(w)})" for e, w in windows]
        print(f"| {os.path.basename(folder)}: {os.path.basename(d)} | " + " | ".join(cells) + " |")
print("\nEach cell: episodes terminated early (their mean return) / whole episodes (their mean return).")
