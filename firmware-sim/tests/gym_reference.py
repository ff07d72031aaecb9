"""gymnasium's own rollout from a set state with a fixed float64 action sequence.

usage: gym_reference.py TASK_ID STATE_JSON ACTIONS_CSV OUT_JSON
Writes [[obs..., reward, terminated, truncated], ...] (Python floats round-trip exactly).
"""
import csv
import json
import sys
import warnings

warnings.filterwarnings("ignore")
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

task_id, state_path, actions_path, out_path = sys.argv[1:5]
env = gym.make(task_id)
env.reset(seed=0)
with open(state_path) as f:
    state = json.load(f)
env.unwrapped.set_state(np.array(state["qpos"], dtype=np.float64), np.array(state["qvel"], dtype=np.float64))
rows = []
with open(actions_path) as f:
    for line in csv.reader(f):
        if not line:
            continue
        action = np.array([float(v) for v in line], dtype=np.float64)
        obs, reward, terminated, truncated, _ = env.step(action)
        rows.append([float(v) for v in obs] + [float(reward), float(terminated), float(truncated)])
with open(out_path, "w") as f:
    json.dump(rows, f)
