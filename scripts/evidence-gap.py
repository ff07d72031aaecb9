#!/usr/bin/env python3
"""Does the gap between two methods change between two sweep cells?

Reads the committed sweep results (`results/evidence/runs/<run>.s<seed>/result.json`) and tests
the difference of two gaps, (A2 - B2) - (A1 - B1), over the seeds' mean returns with a
Welch-Satterthwaite t-test (unequal variances across the four groups). `host-train sweep
--collect` tests one row against its reference; this is the test for the README's part-2 claim
("the gap grows where the observation hides the state"). Standard library only.

    scripts/evidence-gap.py \\
        half-cheetah.da.uniform-0-10 half-cheetah.memoryless.uniform-0-10 \\
        half-cheetah-pos.da.uniform-0-10 half-cheetah-pos.memoryless.uniform-0-10
"""
import argparse
import glob
import json
import math
import os
import statistics


def seed_means(runs_dir, run):
    """Each finished seed's mean return of the run's first evaluation."""
    paths = sorted(glob.glob(os.path.join(runs_dir, f"{run}.s*", "result.json")))
    if len(paths) < 2:
        raise SystemExit(f"evidence-gap: {run}: {len(paths)} finished seed(s) in {runs_dir}, need 2")
    return [json.load(open(p))["evals"][0]["mean_return"] for p in paths]


def t_two_sided_p(t, df):
    """Two-sided p of Student's t with df degrees of freedom (Simpson's rule on the density)."""
    def density(x):
        log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
        return math.exp(log_c) * (1 + x * x / df) ** (-(df + 1) / 2)
    steps = 200_000  # even; error far below the printed 3 decimals for |t| < 50
    h = abs(t) / steps
    area = density(0) + density(abs(t))
    area += sum((4 if i % 2 else 2) * density(i * h) for i in range(1, steps))
    return max(0.0, 1 - 2 * area * h / 3)


def main():
    cli = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    cli.add_argument("a1", help="run id without .sN, method A in cell 1")
    cli.add_argument("b1", help="method B in cell 1")
    cli.add_argument("a2", help="method A in cell 2")
    cli.add_argument("b2", help="method B in cell 2")
    cli.add_argument("--runs", default="results/evidence/runs", help="published runs folder")
    args = cli.parse_args()
    groups = [seed_means(args.runs, r) for r in (args.a1, args.b1, args.a2, args.b2)]
    means = [statistics.mean(g) for g in groups]
    for run, g, m in zip((args.a1, args.b1, args.a2, args.b2), groups, means):
        print(f"{run}: {len(g)} seeds, mean {m:.1f} ({', '.join(f'{x:.1f}' for x in g)})")
    gap1, gap2 = means[0] - means[1], means[2] - means[3]
    terms = [statistics.variance(g) / len(g) for g in groups]
    se = math.sqrt(sum(terms))
    df = sum(terms) ** 2 / sum(v * v / (len(g) - 1) for v, g in zip(terms, groups))
    t = (gap2 - gap1) / se
    print(f"gap 1 {gap1:.1f}, gap 2 {gap2:.1f}, difference {gap2 - gap1:.1f}")
    print(f"Welch-Satterthwaite: t = {t:.3f}, df = {df:.2f}, two-sided p = {t_two_sided_p(t, df):.3f}")


if __name__ == "__main__":
    main()
