#!/usr/bin/env python3
"""Is run A the run B, so far? Compares two metrics.csv files row by row on every column both
have, except the evaluation columns when --no-eval is given (a `train --steps N` run evaluates
at its end, where a longer run does not). Prints the rows and columns compared and the first
difference; exits 1 if there is one.

  python3 results/posture/large-seeds-gate-partial/same-run.py A/metrics.csv B/metrics.csv [--no-eval]
"""
import csv
import sys

args = [a for a in sys.argv[1:] if not a.startswith("--")]
if len(args) != 2:
    sys.exit(__doc__)
a, b = (list(csv.DictReader(open(p))) for p in args)
skip_eval = "--no-eval" in sys.argv
columns = [k for k in a[0] if k in b[0] and not (skip_eval and k.startswith("eval"))]
rows = min(len(a), len(b))
for x, y in zip(a, b):
    for k in columns:
        if x[k] != y[k]:
            print(f"differ at env_steps {x['env_steps']}, column {k}: {x[k]} against {y[k]}")
            sys.exit(1)
print(
    f"equal: {rows} rows (to env_steps {a[rows - 1]['env_steps']}), {len(columns)} columns"
    f" ({len(a[0])} and {len(b[0])} in the files)"
)
