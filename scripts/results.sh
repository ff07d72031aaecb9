#!/usr/bin/env bash
# Evaluates trained blobs with firmware-sim, as the results tables in docs/results.md do: each
# (blob, agent, delay) for 10 episodes with seed 100. Writes results.csv and prints it.
#
#   scripts/results.sh OUT_DIR LABEL=BLOB:AGENT:DELAY [...]
#   scripts/results.sh results da=runs/hc-da/model.blob:belief:uniform:0:10 \
#       da-memoryless=runs/hc-da/model.blob:memoryless:uniform:0:10
#
# AGENT is belief, memoryless, wait or stack; DELAY is any firmware-sim delay spec.
set -euo pipefail
if [ $# -lt 2 ]; then
  sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$1"
shift
"$root/scripts/setup.sh"
(cd "$root" && cargo build --release --quiet -p firmware-sim)
mkdir -p "$out"
echo "label,blob,agent,delay,episodes,seed,mean_return,ci95" > "$out/results.csv.tmp"
for spec in "$@"; do
  label="${spec%%=*}"
  rest="${spec#*=}"
  blob="${rest%%:*}"
  rest="${rest#*:}"
  agent="${rest%%:*}"
  delay="${rest#*:}"
  "$root/target/release/firmware-sim" run --model "$blob" --agent "$agent" --delay "$delay" \
    --episodes 10 --seed 100 --quiet --out "$out/$label" > "$out/$label.txt"
  python3 - "$out/$label/summary.json" "$label" "$blob" "$agent" "$delay" >> "$out/results.csv.tmp" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
print(",".join(sys.argv[2:6] + [str(len(s["episodes"])), str(s["seed"]),
                                 f'{s["mean_return"]:.1f}', f'{s["ci95"]:.1f}']))
PY
done
mv "$out/results.csv.tmp" "$out/results.csv"
column -s, -t < "$out/results.csv" 2>/dev/null || cat "$out/results.csv"
