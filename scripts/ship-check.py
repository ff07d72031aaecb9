#!/usr/bin/env python3
"""Ship check: does a trained blob replace the shipped default? (issue 31's rule)

Usage (from the repository root, after `cargo build --release`):

    python3 scripts/ship-check.py CANDIDATE.blob [--default models/...large-int8.blob]
        [--episodes 20] [--seeds 100 200] [--out ship-check]

CANDIDATE is a run's f32 `model.blob` (it is exported as int8 first, the form that ships) or
an int8 blob. Both blobs run through `firmware-sim run` (the closed loop with the delay filter)
on each delay (U{0,10} and the default CAN preset) and eval seed, `--episodes` episodes each.
The candidate ships when, on every delay and seed, its mean beats the default's and no episode
falls below 0.8 x its mean. The goal for a shipped policy (>= 4,000 on every delay) is reported
beside the verdict, not part of it.

Writes OUT/ship-check.json and OUT/ship-check.md (the table) and prints the table; each
run's summary.json stays in OUT/<blob>/<delay>/seed-<seed>/ and is reused when it is of the
same blob (its CRC), delay, seed and episode count, so a stopped check continues. Exit
status 0 whether or not the candidate ships; non-zero only when a command fails.
"""
import argparse, json, os

from evaluation import (CAN_PRESET, UNIFORM_0_10, check_episodes, crc, evaluate, header, run,
                        upside_down_episodes)

DELAYS = [("U{0,10}", UNIFORM_0_10), ("CAN", CAN_PRESET)]
WORST_OVER_MEAN = 0.8  # no episode below this share of its run's mean
GOAL = 4000.0  # the shipped policy's goal on every delay


def judge(name, blob, blob_crc, delay, seed, episodes, out):
    """One evaluation of BLOB (into OUT/NAME/<delay>/seed-SEED/) and its figures."""
    folder = os.path.join(out, name, delay[0].replace("{", "").replace("}", "").replace(",", "-"),
                          f"seed-{seed}")
    s = evaluate(blob, blob_crc, delay[1], seed, episodes, folder)
    returns = [e["return"] for e in s["episodes"]]
    mean = s["mean_return"]
    return {
        "blob": blob, "delay": delay[1], "seed": seed, "episodes": len(returns),
        "mean": mean, "ci95": s["ci95"], "worst": min(returns),
        "worst_over_mean": min(returns) / mean if mean > 0 else float("nan"),
        "upside_down": upside_down_episodes(s),
        "summary": os.path.join(folder, "summary.json"),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("candidate")
    p.add_argument("--default", default="models/half-cheetah-da-uniform-0-10.large-int8.blob")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 200])
    p.add_argument("--out", default="ship-check")
    a = p.parse_args()
    check_episodes(a.episodes)
    os.makedirs(a.out, exist_ok=True)
    candidate = a.candidate
    if "int8 weights" not in header(candidate):
        candidate = os.path.join(a.out, "candidate.ptq-int8.blob")
        run(["target/release/host-train", "export", "--blob", a.candidate, "--weights", "int8",
             "--out", candidate])
    crcs = {candidate: crc(candidate), a.default: crc(a.default)}
    rows = []
    for delay in DELAYS:
        for seed in a.seeds:
            c = judge("candidate", candidate, crcs[candidate], delay, seed, a.episodes, a.out)
            d = judge("default", a.default, crcs[a.default], delay, seed, a.episodes, a.out)
            rows.append({"delay": delay[0], "seed": seed, "candidate": c, "default": d,
                         "beats": c["mean"] > d["mean"],
                         "no_collapse": c["worst_over_mean"] >= WORST_OVER_MEAN})
    ships = all(r["beats"] and r["no_collapse"] for r in rows)
    goal = all(r["candidate"]["mean"] >= GOAL for r in rows)
    lines = [
        f"Candidate `{a.candidate}` (as `{candidate}`) against the default `{a.default}`, "
        f"{a.episodes} episodes per cell.",
        "",
        "| delay | seed | candidate | worst / mean | upside down | default | worst / mean | upside down | beats | no episode < 0.8 x mean |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c, d = r["candidate"], r["default"]
        def ud(x):
            return "not measured" if x["upside_down"] is None else f"{x['upside_down']} of {x['episodes']}"
        lines.append(
            f"| {r['delay']} | {r['seed']} | {c['mean']:.1f} +- {c['ci95']:.1f} | "
            f"{c['worst_over_mean']:.2f} | {ud(c)} | {d['mean']:.1f} +- {d['ci95']:.1f} | "
            f"{d['worst_over_mean']:.2f} | {ud(d)} | {'yes' if r['beats'] else 'no'} | "
            f"{'yes' if r['no_collapse'] else 'no'} |")
    lines += ["", f"Verdict: **{'ship' if ships else 'do not ship'}**. The rule: on every delay and "
              f"seed the candidate's mean beats the default's and no episode falls below "
              f"{WORST_OVER_MEAN} x its own mean. The goal of >= {GOAL:.0f} on every delay and "
              f"seed: {'met' if goal else 'not met'}."]
    table = "\n".join(lines)
    print(table)
    with open(os.path.join(a.out, "ship-check.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(a.out, "ship-check.json"), "w") as f:
        json.dump({"candidate": a.candidate, "candidate_int8": candidate, "default": a.default,
                   "episodes": a.episodes, "rows": rows, "ships": ships, "goal_met": goal},
                  f, indent=1)


if __name__ == "__main__":
    main()
