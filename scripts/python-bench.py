"""Ticks per second: `firmware-sim run` against the dafilter environment stepping the same
blob's actor on the belief, in one run, back to back; the same environment in two threads
(the step releases the GIL) and as a gymnasium AsyncVectorEnv of 1 and 2 copies."""

import argparse
import json
import os
import pathlib
import platform
import subprocess
import tempfile
import threading
import time

import gymnasium as gym
import numpy as np

import dafilter

ROOT = pathlib.Path(__file__).resolve().parents[1]


def cpu():
    info = {}
    try:
        for line in open("/proc/cpuinfo"):
            k, _, v = line.partition(":")
            if k.strip() in ("model name", "cpu family") and k.strip() not in info:
                info[k.strip()] = v.strip()
    except OSError:
        pass
    return f"{info.get('model name', platform.processor())} (family {info.get('cpu family', '?')}), {os.cpu_count()} cores"


def run_cli(args):
    with tempfile.TemporaryDirectory() as out:
        cmd = [str(ROOT / "target/release/firmware-sim"), "run", "--delay", args.delay,
               "--episodes", str(args.episodes), "--seed", str(args.seed), "--out", out, "--quiet"]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        wall = time.perf_counter() - t
        ticks = sum(e["steps"] for e in json.loads(pathlib.Path(out, "summary.json").read_text())["episodes"])
    return ticks / wall


def env_ticks(args, seed=None):
    """Ticks stepped (the actor on the belief) in `args.episodes` episodes."""
    env = gym.make("dafilter/HalfCheetah-v5", delay=args.delay, observation="belief")
    policy = dafilter.Policy()
    ticks = 0
    for e in range(args.episodes):
        obs, _ = env.reset(seed=args.seed if seed is None else seed) if e == 0 else env.reset()
        while True:
            obs, _, term, trunc, _ = env.step(policy.act(obs))
            ticks += 1
            if term or trunc:
                break
    return ticks


def run_env(args):
    t = time.perf_counter()
    ticks = env_ticks(args)
    return ticks / (time.perf_counter() - t)


def run_threads(args, n):
    counts = [0] * n

    def work(i):
        counts[i] = env_ticks(args, seed=args.seed + i)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(n)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    wall = time.perf_counter() - t
    return sum(counts) / wall


def run_vector(args, n, with_policy, kind=gym.vector.AsyncVectorEnv):
    """A vector env of `n` copies (AsyncVectorEnv: one process each; dafilter's
    ThreadVectorEnv: one thread each); the actions from the blob's actor in this process (an
    agent's loop), or a fixed action (the environments' own throughput)."""
    make = lambda: gym.make("dafilter/HalfCheetah-v5", delay=args.delay, observation="belief")
    vec = kind([make] * n)
    policy = dafilter.Policy()
    obs, _ = vec.reset(seed=[args.seed + i for i in range(n)])
    steps = args.episodes * 1000
    fixed = np.full((n, 6), 0.3, np.float32)
    t = time.perf_counter()
    for _ in range(steps):
        actions = np.stack([policy.act(o) for o in obs]) if with_policy else fixed
        obs, *_ = vec.step(actions)
    wall = time.perf_counter() - t
    vec.close()
    return n * steps / wall


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--delay", default="uniform:0:10")
    p.add_argument("--episodes", type=int, default=3, help="1000-tick episodes per measurement")
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--out", default=str(ROOT / "bench-out/python.json"))
    args = p.parse_args()
    cli = run_cli(args)
    env = run_env(args)
    cli2 = run_cli(args)  # again after the environment: the pair brackets it
    threads1 = run_threads(args, 1)
    threads2 = run_threads(args, 2)
    vec1, vec2 = run_vector(args, 1, False), run_vector(args, 2, False)
    pvec1, pvec2 = run_vector(args, 1, True), run_vector(args, 2, True)
    tv = dafilter.ThreadVectorEnv
    tvec1, tvec2 = run_vector(args, 1, False, tv), run_vector(args, 2, False, tv)
    ptvec1, ptvec2 = run_vector(args, 1, True, tv), run_vector(args, 2, True, tv)
    result = {
        "cpu": cpu(),
        "delay": args.delay,
        "episodes": args.episodes,
        "firmware_sim_run_ticks_per_s": [round(cli), round(cli2)],
        "env_ticks_per_s": round(env),
        "env_over_run": round(env / ((cli + cli2) / 2), 3),
        "threads_ticks_per_s": {"1": round(threads1), "2": round(threads2)},
        "threads_scaling": round(threads2 / threads1, 2),
        "async_vector_ticks_per_s": {"1": round(vec1), "2": round(vec2)},
        "async_vector_scaling": round(vec2 / vec1, 2),
        "async_vector_with_policy_ticks_per_s": {"1": round(pvec1), "2": round(pvec2)},
        "async_vector_with_policy_scaling": round(pvec2 / pvec1, 2),
        "thread_vector_ticks_per_s": {"1": round(tvec1), "2": round(tvec2)},
        "thread_vector_scaling": round(tvec2 / tvec1, 2),
        "thread_vector_with_policy_ticks_per_s": {"1": round(ptvec1), "2": round(ptvec2)},
        "thread_vector_with_policy_scaling": round(ptvec2 / ptvec1, 2),
    }
    print(f"CPU: {result['cpu']}; {args.episodes} episodes of HalfCheetah, the shipped blob, delay {args.delay}")
    print(f"firmware-sim run      {cli:8.0f} and {cli2:8.0f} ticks/s (before and after)")
    print(f"dafilter env + Policy {env:8.0f} ticks/s  ({result['env_over_run']:.3f} of run)")
    print(f"two threads           {threads2:8.0f} ticks/s against {threads1:.0f} in one ({result['threads_scaling']:.2f}x: the step releases the GIL)")
    print(f"AsyncVectorEnv 2      {vec2:8.0f} ticks/s against {vec1:.0f} with 1 copy ({result['async_vector_scaling']:.2f}x; a fixed action)")
    print(f"  with the actor      {pvec2:8.0f} ticks/s against {pvec1:.0f} with 1 copy ({result['async_vector_with_policy_scaling']:.2f}x; the actor in the main process)")
    print(f"ThreadVectorEnv 2     {tvec2:8.0f} ticks/s against {tvec1:.0f} with 1 copy ({result['thread_vector_scaling']:.2f}x; a fixed action)")
    print(f"  with the actor      {ptvec2:8.0f} ticks/s against {ptvec1:.0f} with 1 copy ({result['thread_vector_with_policy_scaling']:.2f}x)")
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
