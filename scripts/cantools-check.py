#!/usr/bin/env python3
"""Checks firmware-sim's DBC signal encoding against cantools, bit for bit.

Reads a JSON file written by firmware-sim/tests/dbc.rs:
  {"dbc": PATH, "cases": [{"message": NAME, "values": {SIGNAL: VALUE}, "data": HEX,
                           "decoded": {SIGNAL: VALUE}}]}
encodes each case's values with cantools (scaling, strict range checks, no padding) and
compares the bytes with `data`; decodes `data` with cantools and compares each physical
value with `decoded` exactly. Prints the first mismatches and exits 1 if there are any.
"""
import json
import sys

import cantools

spec = json.load(open(sys.argv[1]))
db = cantools.database.load_file(spec["dbc"], strict=True)
bad = 0
for i, case in enumerate(spec["cases"]):
    msg = db.get_message_by_name(case["message"])
    ours = bytes.fromhex(case["data"])
    ref = msg.encode(case["values"], scaling=True, padding=False, strict=True)
    if ref != ours:
        bad += 1
        if bad <= 10:
            print(f"case {i} {msg.name}: cantools {ref.hex()} ours {ours.hex()} values {case['values']}")
        continue
    dec = msg.decode(ours, decode_choices=False, scaling=True)
    for name, v in case["decoded"].items():
        if float(dec[name]) != float(v):
            bad += 1
            if bad <= 10:
                print(f"case {i} {msg.name}.{name}: cantools decodes {dec[name]!r}, ours {v!r}")
print(f"{len(spec['cases'])} cases, {bad} mismatches")
sys.exit(1 if bad else 0)
