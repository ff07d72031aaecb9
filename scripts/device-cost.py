#!/usr/bin/env python3
"""What a larger device model would cost on the Cortex-M4F: blob size (flash) and
instructions per tick, from the tensor shapes (filter_core::blob::tensor_shape) and the
kernels' measured 4.4 instructions per multiply-accumulate (scripts/bench.sh), priced with
tests/src/cycles.rs' 1.06-1.47 cycles per instruction at 168 MHz.

For the reference model this gives 633 KB without the decoder (the blob is 648 KB with its
header and table) and 0.62 M instructions for an on-time tick (measured: 0.61 M), 4.4 M for
an 8-step budget tick (measured worst: 3.8-4.1 M).

usage: scripts/device-cost.py [DETER HIDDEN GROUPS CLASSES ...]   (default: three sizes)
"""
import sys

INSN_PER_MAC = 4.4
CYCLES = (1.06, 1.47)
HZ = 168e6


def cost(t, h, g, c, o=17, a=6):
    z = g * c
    f = t + z
    w = {
        "enc": h * o, "img": h * (z + a), "gru": 3 * t * (h + t), "prior1": h * t, "prior2": z * h,
        "post1": h * (t + h), "post2": z * h, "actor1": h * f, "actor2": 2 * a * h,
    }
    vectors = 2 * o + 2 * a + 2 * h + 2 * h + 6 * t + (2 * h + z) * 2 + 2 * h + 2 * a
    flash_kb = (sum(w.values()) + vectors) * 4 / 1024
    post = w["enc"] + w["img"] + w["gru"] + w["post1"] + w["post2"]
    actor = w["actor1"] + w["actor2"]
    return flash_kb, post, actor


def ms(insn):
    return f"{insn * CYCLES[0] / HZ * 1e3:.1f}-{insn * CYCLES[1] / HZ * 1e3:.1f} ms"


sizes = [(128, 96, 8, 8), (256, 256, 16, 16), (512, 512, 32, 32)]
if len(sys.argv) > 1:
    v = [int(x) for x in sys.argv[1:]]
    sizes = [tuple(v[i:i + 4]) for i in range(0, len(v), 4)]
print("| deter, hidden, latents | blob (no decoder) | on-time tick | tick with an 8-step budget |")
print("|---|---|---|---|")
for t, h, g, c in sizes:
    kb, post, actor = cost(t, h, g, c)
    on_time = (post + actor) * INSN_PER_MAC
    budget = (8 * post + actor) * INSN_PER_MAC
    print(f"| {t}, {h}, {g}x{c} | {kb:,.0f} KB | {on_time / 1e6:.2f} M insn, {ms(on_time)} | "
          f"{budget / 1e6:.1f} M insn, {ms(budget)} |")
