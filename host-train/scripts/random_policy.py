# The random-policy reference for the README: uniform actions in gymnasium HalfCheetah-v5.
# Run: .deps/venv/bin/python host-train/scripts/random_policy.py
import warnings; warnings.filterwarnings("ignore")
import gymnasium as gym, numpy as np
env = gym.make("HalfCheetah-v5")
rets = []
for ep in range(10):
    obs, _ = env.reset(seed=ep)
    rng = np.random.default_rng(ep)
    total = 0.0
    while True:
        obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, size=6))
        total += r
        if term or trunc: break
    rets.append(total)
print("random policy HalfCheetah-v5 return over 10 episodes: mean %.1f, std %.1f, min %.1f, max %.1f" % (np.mean(rets), np.std(rets), min(rets), max(rets)))
