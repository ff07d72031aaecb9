#!/usr/bin/env bash
# The JAX reference for host-train's speed: the same update in JAX (jit, CPU), run back to back
# with `host-train bench` on this machine. Installs jax into .deps/jax-venv (PyPI); not part of
# the tests. Writes bench-out/host-train.json and bench-out/jax.json and prints the ratios.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
if [ ! -x .deps/jax-venv/bin/python ]; then
  python3 -m venv .deps/jax-venv
  .deps/jax-venv/bin/pip install -q --disable-pip-version-check "jax[cpu]"
fi
cargo build --release --quiet -p host-train
mkdir -p bench-out
target/release/host-train bench --json bench-out/host-train.json
: > bench-out/jax.jsonl
for args in "--deter 128 --hidden 96 --groups 8 --classes 8 --starts 256" "--deter 128 --hidden 96 --groups 8 --classes 8 --starts 1024" \
            "--deter 256 --hidden 256 --groups 16 --classes 16 --starts 256" "--deter 256 --hidden 256 --groups 16 --classes 16 --starts 1024"; do
  # shellcheck disable=SC2086
  .deps/jax-venv/bin/python host-train/scripts/jax_rssm_bench.py $args | tee -a bench-out/jax.jsonl
done
.deps/venv/bin/python - <<'PY'
import json
ours = json.load(open("bench-out/host-train.json"))
jax = [json.loads(l) for l in open("bench-out/jax.jsonl")]
print("candle (host-train) against JAX jit, same model and batch, back to back on this machine")
print(f"{'model':<20} {'imag':>6} {'candle wm ms':>13} {'jax wm ms':>10} {'ratio':>6} {'candle ac ms':>13} {'jax ac ms':>10} {'ratio':>6} {'beliefs ms':>11}")
for o, j in zip(ours, jax):
    ac = o["imagination_ms"] + o["actor_critic_ms"]  # JAX times rollout and losses as one jitted step
    print(f"{o['model']:<20} {j['starts']:>6} {o['world_model_ms']:>13.1f} {j['world_model_ms']:>10.1f} {o['world_model_ms']/j['world_model_ms']:>5.2f}x {ac:>13.1f} {j['actor_critic_ms']:>10.1f} {ac/j['actor_critic_ms']:>5.2f}x {o['beliefs_ms']:>11.1f}")
print("(the JAX script has no delay-aware belief step; candle's is listed separately)")
PY
