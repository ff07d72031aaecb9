#!/usr/bin/env python3
"""Where the large model's policies turn over (issue 31), run from the repository root.

Runs each blob through `firmware-sim run` without delays and under U{0,10} (the training
delay), recording the torso's pitch (HalfCheetah's observation 1, `--signal 1`: the true pitch
and the belief's decoded pitch per tick), and prints per blob and delay: the return, how many
episodes ran mostly upside down, the standard deviation of the pitch over the upright ticks
(how far the gait rocks), the belief's mean pitch error on upright ticks and on those past
0.8 rad, and the ticks of the first turn-over per episode.

    python3 results/posture/large-seeds-flipend/flips.py [--episodes 10] [--seed 100] [--out flips] BLOB...
"""
import argparse, csv, math, os, subprocess, collections

ap = argparse.ArgumentParser()
ap.add_argument("blobs", nargs="+")
ap.add_argument("--episodes", type=int, default=10)
ap.add_argument("--seed", type=int, default=100)
ap.add_argument("--out", default="flips")
ap.add_argument("--bin", default="target/release/firmware-sim")
a = ap.parse_args()

print("| blob | delay | return | mostly upside down | pitch sd (upright ticks) | belief pitch error | past 0.8 rad: share, error | first turn-over (tick) per episode |")
print("|---|---|---|---|---|---|---|---|")
for blob in a.blobs:
    name = os.path.basename(os.path.dirname(blob)) or blob
    for delay in ["fixed:0", "uniform:0:10"]:
        out = os.path.join(a.out, f"{name}.{delay.replace(':', '-')}")
        subprocess.run([a.bin, "run", "--model", blob, "--delay", delay, "--episodes", str(a.episodes),
                        "--seed", str(a.seed), "--signal", "1", "--out", out, "--quiet"],
                       check=True, stdout=subprocess.DEVNULL)
        rows = list(csv.DictReader(open(os.path.join(out, "steps.csv"))))
        eps = collections.defaultdict(list)
        for r in rows:
            eps[int(r["episode"])].append(r)
        pitch = lambda r: float(r["signal_true"])
        err = lambda r: abs(float(r["signal_belief"]) - pitch(r))
        up = [r for r in rows if math.cos(pitch(r)) >= 0]
        far = [r for r in up if abs(pitch(r)) > 0.8]
        returns = [sum(float(r["reward"]) for r in e) for e in eps.values()]
        mostly = sum(sum(math.cos(pitch(r)) < 0 for r in e) > 0.5 * len(e) for e in eps.values())
        first = []
        for e in eps.values():
            t = next((int(r["tick"]) for r in e if math.cos(pitch(r)) < 0), None)
            first.append("-" if t is None else str(t))
        sd = math.sqrt(sum(pitch(r) ** 2 for r in up) / max(1, len(up)))
        print(f"| {name} | {delay} | {sum(returns) / len(returns):.1f} | {mostly} of {len(eps)} | {sd:.2f} | "
              f"{sum(map(err, up)) / max(1, len(up)):.3f} | {len(far) / max(1, len(up)):.3f}, "
              f"{sum(map(err, far)) / max(1, len(far)):.3f} | {' '.join(first)} |")
