#!/usr/bin/env python3
"""A second set of evaluation episodes for the published blobs of results folders: each run's
final `model.blob` in RESULTS/runs/ (the sweep's plans evaluate on eval seed 100) through
`firmware-sim run` on eval seed 200 (or --seed), U{0,10} and the default CAN preset, 20
episodes each, the same rules as the sweep's table (run from the repository root after
`cargo build --release`):

    python3 results/posture/large-seeds-flipend/second-seed.py results/posture/large-seeds-early-flipend10

A run is picked and judged on seed 100's episodes; these are episodes it was not picked on.
Each summary.json is kept in RESULTS/eval-seed-SEED/<run>/<delay>/ (steps.csv is dropped: 2.4 MB
per evaluation) and reused when it is of the same blob (its CRC), delay, seed and episode
count, so a stopped call continues. Prints one table row per run.

--sample-actions evaluates the policy the training episodes ran instead (a seeded sample of the
actor's distribution, `firmware-sim run --sample-actions`), into RESULTS/eval-seed-SEED-sampled/;
--delays U010 (or CAN) evaluates on that delay only."""
import argparse, glob, os, sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "scripts"))
from evaluation import CAN_PRESET, UNIFORM_0_10, check_episodes, crc, evaluate, upside_down_episodes

DELAYS = [("U010", UNIFORM_0_10), ("CAN", CAN_PRESET)]


def cell(s):
    rs = [e["return"] for e in s["episodes"]]
    m = s["mean_return"]
    ud = upside_down_episodes(s)
    ud = "not measured" if ud is None else f"{ud} of {len(rs)}"
    return f"{m:.1f} +- {s['ci95']:.1f} | {min(rs) / m:.2f} | {ud}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("results", nargs="+")
    p.add_argument("--seed", type=int, default=200)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--sample-actions", action="store_true")
    p.add_argument("--delays", nargs="+", choices=[label for label, _ in DELAYS],
                   default=[label for label, _ in DELAYS])
    a = p.parse_args()
    check_episodes(a.episodes)
    delays = [(label, delay) for label, delay in DELAYS if label in a.delays]
    folder = f"eval-seed-{a.seed}" + ("-sampled" if a.sample_actions else "")
    actions = ", sampled" if a.sample_actions else ""
    names = {"U010": "U{0,10}", "CAN": "CAN"}
    print("| run | " + " | ".join(f"{names[label]}, seed {a.seed}{actions} | worst / mean | upside down"
                                  for label, _ in delays) + " |")
    print("|---|" + "---|---|---|" * len(delays))
    for results in a.results:
        for run in sorted(glob.glob(f"{results}/runs/*/model.blob")):
            name = os.path.basename(os.path.dirname(run))
            blob_crc = crc(run)
            cells = [cell(evaluate(run, blob_crc, delay, a.seed, a.episodes,
                                   os.path.join(results, folder, name, label),
                                   keep_steps=False, sample_actions=a.sample_actions))
                     for label, delay in delays]
            print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
