"""Trains a linear policy on a CAN-delayed task with the cross-entropy method: numpy only.

    .deps/venv/bin/python firmware-sim/python/examples/train_linear.py --iterations 20

Each candidate acts on the newest frame received and its age (``observation="newest"``, the
memoryless agent's input) under the delay it is given; the mean of the best fifth becomes the
next search distribution. Seeded: the same arguments give the same numbers."""

import argparse

import gymnasium as gym
import numpy as np

import dafilter  # noqa: F401  (registers the environments)


def episode_return(env, weights, seed):
    obs, _ = env.reset(seed=seed)
    total = 0.0
    while True:
        action = np.tanh(weights @ np.append(obs, 1.0)).astype(np.float32)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        if terminated or truncated:
            return total


def train(env_id="dafilter/HalfCheetah-v5", delay="can:125k:load=0.8:offset=0.25", iterations=20,
          candidates=16, ticks=300, seed=0):
    env = gym.make(env_id, observation="newest", delay=delay, time_limit=ticks)
    n_in, n_out = env.observation_space.shape[0] + 1, env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    mean, std = np.zeros((n_out, n_in)), np.full((n_out, n_in), 0.5)
    history = []
    for it in range(iterations):
        population = mean + std * rng.standard_normal((candidates, n_out, n_in))
        returns = np.array([episode_return(env, w, seed + it) for w in population])
        elite = population[np.argsort(returns)[-max(2, candidates // 5):]]
        mean, std = elite.mean(axis=0), elite.std(axis=0) + 0.02
        history.append(float(returns.mean()))
        print(f"iteration {it:3d}: mean return {returns.mean():9.1f}, best {returns.max():9.1f}")
    return mean, history


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="dafilter/HalfCheetah-v5")
    p.add_argument("--delay", default="can:125k:load=0.8:offset=0.25")
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--candidates", type=int, default=16)
    p.add_argument("--ticks", type=int, default=300)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    train(a.env, a.delay, a.iterations, a.candidates, a.ticks, a.seed)
