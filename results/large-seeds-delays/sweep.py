#!/usr/bin/env python3
"""Return and posture of the larger model's published blobs (the 100k runs and the 200k one)
across delay laws (issue 31),
run from the repository root after `cargo build --release -p firmware-sim`:

    python3 results/large-seeds-delays/sweep.py            # writes results.csv, prints results.md

Each blob is run by `firmware-sim run` for 20 episodes (seed 100, the plans' evaluation seed)
under each delay law, from no delay to a fixed 10 ticks; the table gives the mean return and
how many episodes ran mostly upside down (> 0.5 of their ticks, firmware-sim's
summary::MOSTLY_UPSIDE_DOWN). It asks whether a seed that turns over under U{0,10} does so at
every delay (its gait) or only when its frames are stale (its belief under delay).
"""
import csv, json, os, subprocess, sys, tempfile

RUN = "half-cheetah.da.uniform-0-10.large"
BLOBS = [
    ("plain seed 0", f"results/large-int8/runs/{RUN}.s0/model.blob"),
    ("plain seed 1", f"results/large-seeds/runs/{RUN}.s1/model.blob"),
    ("plain seed 2", f"results/large-seeds/runs/{RUN}.s2/model.blob"),
    ("plain seed 1 at 200k", f"results/large-200k/runs/{RUN}.s1/model.blob"),
    ("gate seed 0", f"results/posture/large-seeds-gate/runs/{RUN}.restart30000.s0/model.blob"),
    ("gate seed 3 (attempt 1)", f"results/posture/large-seeds-gate-from1/runs/{RUN}.restart30000.from1.s3/model.blob"),
    ("gate seed 4 (attempt 2)", f"results/posture/large-seeds-gate-from2/runs/{RUN}.restart30000.from2.s4/model.blob"),
]
DELAYS = ["fixed:0", "uniform:0:3", "uniform:0:6", "uniform:0:10", "fixed:5", "fixed:10"]
EPISODES, SEED, MOSTLY = 20, 100, 0.5
SIM = os.environ.get("FIRMWARE_SIM", "target/release/firmware-sim")

rows = []
with tempfile.TemporaryDirectory() as tmp:
    for name, blob in BLOBS:
        if not os.path.exists(blob):
            print(f"{blob}: missing, skipped", file=sys.stderr)
            continue
        for delay in DELAYS:
            out = os.path.join(tmp, "run")
            subprocess.run([SIM, "run", "--model", blob, "--delay", delay, "--episodes",
                            str(EPISODES), "--seed", str(SEED), "--out", out],
                           check=True, stdout=subprocess.DEVNULL)
            s = json.load(open(os.path.join(out, "summary.json")))
            eps = s["episodes"]
            down = sum(e["upside_down"] > MOSTLY for e in eps)
            rows.append({"blob": name, "path": blob, "delay": delay, "episodes": len(eps),
                         "mean_return": round(s["mean_return"], 2), "ci95": round(s["ci95"], 2),
                         "worst_over_mean": round(min(e["return"] for e in eps) / s["mean_return"], 3),
                         "mostly_upside_down": down})
            print(f"{name} {delay}: {s['mean_return']:.1f} ({down} of {len(eps)})", file=sys.stderr)

here = os.path.dirname(os.path.abspath(__file__))
with open(os.path.join(here, "results.csv"), "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
print("| blob | " + " | ".join(DELAYS) + " |")
print("|---|" + "---|" * len(DELAYS))
for name, _ in BLOBS:
    cells = {r["delay"]: f"{r['mean_return']:.0f} ({r['mostly_upside_down']})" for r in rows if r["blob"] == name}
    if cells:
        print(f"| {name} | " + " | ".join(cells[d] for d in DELAYS) + " |")
