#!/usr/bin/env bash
# The JAX reference for host-train's speed: the same update in JAX (jit, CPU), run back to back
# with `host-train bench` on this machine. Installs jax into .deps/jax-venv (PyPI); not part of
# the tests. Writes bench-out/host-train.json and bench-out/jax.jsonl and prints the ratios.
# --large measures the shipped larger device model alone (deter 256, hidden 192, 16 x 16; the
# trainer's 256 starts and backprop actor gradient), host-train's tape engine against JAX.
#
#   scripts/bench-jax.sh [--busy] [--reference-only] [--large] [--threads N]
#
# --busy runs one competing busy process (a spinning Python loop) during both benchmarks, as
# when another job shares the machine. --threads is host-train's (default 1); JAX uses its own
# default (all cores).
set -euo pipefail
cd "$(dirname "$0")/.."
busy=0 reference_only="" large=0 threads=1
while [ $# -gt 0 ]; do
  case "$1" in
    --busy) busy=1 ;;
    --reference-only) reference_only="--reference-only" ;;
    --large) large=1 ;;
    --threads) threads="$2"; shift ;;
    *) echo "bench-jax.sh: unknown option $1 (see the header of this script)" >&2; exit 2 ;;
  esac
  shift
done
scripts/setup.sh
if [ ! -x .deps/jax-venv/bin/python ]; then
  python3 -m venv .deps/jax-venv
  .deps/jax-venv/bin/pip install -q --disable-pip-version-check "jax[cpu]"
fi
cargo build --release --quiet -p host-train
mkdir -p bench-out
if [ "$busy" = 1 ]; then
  python3 -c "while True: pass" &
  busy_pid=$!
  trap 'kill $busy_pid 2>/dev/null || true' EXIT
  echo "(one competing busy process running: pid $busy_pid)"
fi
: > bench-out/jax.jsonl
if [ "$large" = 1 ]; then
  target/release/host-train bench --model large --tape-only --threads "$threads" --json bench-out/host-train.json
  for grad in reinforce backprop; do
    .deps/jax-venv/bin/python host-train/scripts/jax_rssm_bench.py --deter 256 --hidden 192 --groups 16 --classes 16 --starts 256 --actor-grad "$grad" | tee -a bench-out/jax.jsonl
  done
else
  # shellcheck disable=SC2086
  target/release/host-train bench --threads "$threads" $reference_only --json bench-out/host-train.json
  models=("--deter 128 --hidden 96 --groups 8 --classes 8")
  [ -z "$reference_only" ] && models+=("--deter 256 --hidden 256 --groups 16 --classes 16")
  for m in "${models[@]}"; do
    for starts in 256 1024; do
      for grad in reinforce backprop; do
        # shellcheck disable=SC2086
        .deps/jax-venv/bin/python host-train/scripts/jax_rssm_bench.py $m --starts "$starts" --actor-grad "$grad" | tee -a bench-out/jax.jsonl
      done
    done
  done
fi
.deps/venv/bin/python - <<'PY'
import json
ours = json.load(open("bench-out/host-train.json"))
jax = [json.loads(l) for l in open("bench-out/jax.jsonl")]
def find(rows, **kw):
    return next(r for r in rows if all(r.get(k) == v for k, v in kw.items()))
print("host-train against JAX jit, same model, batch 16 x 64, horizon 15, back to back on this machine")
print("total = world model + beliefs + imagination + actor-critic (ours; JAX has no belief step)")
print(f"{'model':<20} {'starts':>6} {'actor grad':>10} {'JAX ms':>8} {'candle ms':>10} {'ratio':>6} {'tape ms':>8} {'ratio':>6}   tape parts: wm / beliefs / imagine / ac")
for j in jax:
    label = "reference (device)" if j["deter"] == 128 else ("large" if j["hidden"] == 192 else "256-unit")
    imag = f"{j['starts']}x15"
    tape = find(ours, model=label, imagination=imag, engine="tape", actor_grad=j["actor_grad"])
    jt = j["world_model_ms"] + j["actor_critic_ms"]
    cand = [r for r in ours if r["model"] == label and r["imagination"] == imag and r["engine"] == "candle" and r["actor_grad"] == j["actor_grad"]]
    c = f"{cand[0]['total_ms']:>10.1f} {cand[0]['total_ms'] / jt:>5.2f}x" if cand else f"{'-':>10} {'-':>6}"
    print(f"{label:<20} {j['starts']:>6} {j['actor_grad']:>10} {jt:>8.1f} {c} {tape['total_ms']:>8.1f} {tape['total_ms'] / jt:>5.2f}x"
          f"   {tape['world_model_ms']:.1f} / {tape['beliefs_ms']:.1f} / {tape['imagination_ms']:.1f} / {tape['actor_critic_ms']:.1f}"
          f"  (JAX wm {j['world_model_ms']:.1f}, ac {j['actor_critic_ms']:.1f})")
PY
