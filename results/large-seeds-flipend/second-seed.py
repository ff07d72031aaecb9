#!/usr/bin/env python3
"""A second set of evaluation episodes for the published blobs of results folders: each run's
final `model.blob` in RESULTS/runs/ (the sweep's plans evaluate on eval seed 100) through
`firmware-sim run` on eval seed 200 (or --seed), U{0,10} and the default CAN preset, 20
episodes each, the same rules as the sweep's table (run from the repository root after
`cargo build --release`):

    python3 results/large-seeds-flipend/second-seed.py results/large-seeds-early-flipend10

A run is picked and judged on seed 100's episodes; these are episodes it was not picked on.
Each summary.json is kept in RESULTS/eval-seed-SEED/<run>/<delay>/ (steps.csv is dropped: 2.4 MB
per evaluation) and reused when it is of the same blob (its CRC), delay, seed and episode
count, so a stopped call continues. Prints one table row per run."""
import argparse, glob, json, os, subprocess, sys

MOSTLY = 0.5  # firmware_sim::summary::MOSTLY_UPSIDE_DOWN
DELAYS = [("U010", "uniform:0:10"), ("CAN", "can:125k:load=0.8:offset=0.25:ber=2e-5")]


def crc(blob):
    out = subprocess.run(["target/release/host-train", "inspect", blob], check=True,
                         capture_output=True, text=True).stdout.splitlines()[0]
    words = out.replace(",", " ").split()
    return words[words.index("crc") + 1]


def evaluate(blob, blob_crc, delay, seed, episodes, folder):
    summary = os.path.join(folder, "summary.json")
    if os.path.exists(summary):
        s = json.load(open(summary))
        if (s["model"]["crc"] == blob_crc and s["delay"] == delay and s["seed"] == seed
                and len(s["episodes"]) == episodes):
            return s
    cmd = ["target/release/firmware-sim", "run", "--model", blob, "--delay", delay,
           "--episodes", str(episodes), "--seed", str(seed), "--out", folder, "--quiet"]
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    os.remove(os.path.join(folder, "steps.csv"))
    return json.load(open(summary))


def cell(s):
    rs = [e["return"] for e in s["episodes"]]
    ud = [e["upside_down"] for e in s["episodes"]]
    m = s["mean_return"]
    return f"{m:.1f} +- {s['ci95']:.1f} | {min(rs) / m:.2f} | {sum(u > MOSTLY for u in ud)} of {len(ud)}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("results", nargs="+")
    p.add_argument("--seed", type=int, default=200)
    p.add_argument("--episodes", type=int, default=20)
    a = p.parse_args()
    if a.episodes < 10:
        sys.exit("--episodes: at least 10 (fewer let the noise pass for a result)")
    print(f"| run | U{{0,10}}, seed {a.seed} | worst / mean | upside down | CAN, seed {a.seed} | worst / mean | upside down |")
    print("|---|---|---|---|---|---|---|")
    for results in a.results:
        for run in sorted(glob.glob(f"{results}/runs/*/model.blob")):
            name = os.path.basename(os.path.dirname(run))
            blob_crc = crc(run)
            cells = [cell(evaluate(run, blob_crc, delay, a.seed, a.episodes,
                                   os.path.join(results, f"eval-seed-{a.seed}", name, label)))
                     for label, delay in DELAYS]
            print(f"| {name} | {cells[0]} | {cells[1]} |", flush=True)


if __name__ == "__main__":
    main()
