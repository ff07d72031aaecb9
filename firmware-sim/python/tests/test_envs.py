"""The dafilter package: gymnasium's checks on every task and observation kind, seeds, the
shipped policy against `firmware-sim run` bit for bit, frames only from the bus, refusals.

Run by scripts/test.sh after the package is installed into the project's virtualenv."""

import csv
import json
import os
import pathlib
import subprocess
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dafilter

ROOT = pathlib.Path(__file__).resolve().parents[3]
KINDS = ("frames", "newest", "belief")


def firmware_sim():
    """The firmware-sim binary the test build made (or $FIRMWARE_SIM)."""
    if os.environ.get("FIRMWARE_SIM"):
        return os.environ["FIRMWARE_SIM"]
    for profile in ("debug", "release"):
        p = ROOT / "target" / profile / "firmware-sim"
        if p.is_file():
            return str(p)
    pytest.skip("no firmware-sim binary (cargo build -p firmware-sim)")


@pytest.mark.parametrize("env_id", dafilter.env_ids())
@pytest.mark.parametrize("kind", KINDS)
def test_gymnasium_check_env_passes_on_every_task_and_kind(env_id, kind):
    env = gym.make(env_id, observation=kind, delay="uniform:0:3", max_delay=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unbounded Box spaces: the frames' values are
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


def episode(env, seed, ticks, actions):
    obs, info = env.reset(seed=seed)
    trace = [obs]
    for t in range(ticks):
        obs, r, term, trunc, info = env.step(actions(t))
        trace.append((obs, r, info["arrived"]))
        if term or trunc:
            break
    return trace


def same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


@pytest.mark.parametrize("kind", KINDS)
def test_the_same_seed_gives_the_same_trajectory(kind):
    env = gym.make("dafilter/HalfCheetah-v5", observation=kind, delay="can:125k:load=0.8:offset=0.25")
    act = lambda t: np.full(6, np.sin(0.3 * t), np.float32)
    a, b, c = episode(env, 3, 80, act), episode(env, 3, 80, act), episode(env, 4, 80, act)
    assert all(same(x, y) for x, y in zip(a, b)) and len(a) == len(b)
    assert not all(same(x, y) for x, y in zip(a, c))


def test_the_shipped_policy_on_the_belief_is_firmware_sim_run_bit_for_bit(tmp_path):
    seed, delay = 9, "uniform:0:10"
    out = tmp_path / "run"
    subprocess.run(
        [firmware_sim(), "run", "--delay", delay, "--episodes", "1", "--seed", str(seed),
         "--out", str(out), "--quiet"],
        check=True, capture_output=True,
    )
    with open(out / "steps.csv") as f:
        expected = [float(r["action_0"]) for r in csv.DictReader(f)]
    ret_expected = json.loads((out / "summary.json").read_text())["episodes"][0]["return"]

    env = gym.make("dafilter/HalfCheetah-v5", delay=delay, observation="belief")
    policy = dafilter.Policy()
    obs, _ = env.reset(seed=seed)
    commands, ret = [], 0.0
    while True:
        obs, r, term, trunc, info = env.step(policy.act(obs))
        commands.append(info["command"][0])
        ret += r
        if term or trunc:
            break
    assert commands == expected, "per-tick actions"
    assert ret == ret_expected, "the return"


@pytest.mark.parametrize("delay", ["uniform:0:10", "can:125k:load=0.8:offset=0.25:ber=2e-5"])
def test_frames_are_the_ones_the_bus_delivered_and_none_from_the_future(delay):
    # Actions that do not depend on the observation: the plant's trajectory is the same under
    # any delay, so every delivered frame must be the undelayed run's frame of its tick.
    act = lambda t: np.full(6, np.cos(0.17 * t), np.float32)
    sent = gym.make("dafilter/HalfCheetah-v5", observation="frames", delay="fixed:0", max_delay=10)
    late = gym.make("dafilter/HalfCheetah-v5", observation="frames", delay=delay, max_delay=10)
    truth = [o["obs"][0].copy() for o in (x if isinstance(x, dict) else x[0] for x in episode(sent, 1, 120, act))]
    obs, info = late.reset(seed=1)
    seen, oldest = 0, 0
    for t in range(120):
        for i in np.flatnonzero(obs["mask"]):
            tick, age = int(obs["tick"][i]), int(obs["age"][i])
            assert tick <= info["tick"] and age == info["tick"] - tick, "a frame from the future"
            assert np.array_equal(obs["obs"][i], truth[tick]), "not the frame the bus was sent"
            seen, oldest = seen + 1, max(oldest, age)
        obs, _, _, _, info = late.step(act(t))
    assert seen > 80 and oldest >= 1


def cli_error(*args):
    p = subprocess.run([firmware_sim(), "run", *args, "--quiet"], capture_output=True, text=True)
    assert p.returncode != 0
    return p.stderr.strip().removeprefix("firmware-sim: error: ")


def test_bad_arguments_raise_with_the_cli_messages(tmp_path):
    with pytest.raises(ValueError) as e:
        dafilter.DelayedEnv(task="half-cheeta")
    assert str(e.value) in cli_error("--task", "half-cheeta")
    with pytest.raises(ValueError) as e:
        dafilter.DelayedEnv(delay="uniform:3:1")
    assert str(e.value) in cli_error("--delay", "uniform:3:1")
    blob = dafilter.shipped_blob("half-cheetah")
    (tmp_path / "hc.blob").write_bytes(blob)
    with pytest.raises(ValueError) as e:
        dafilter.DelayedEnv(task="hopper", model=blob)
    assert str(e.value) in cli_error("--task", "hopper", "--model", str(tmp_path / "hc.blob"))
    corrupt = bytearray(blob)
    corrupt[200] ^= 0x10
    (tmp_path / "bad.blob").write_bytes(bytes(corrupt))
    with pytest.raises(ValueError) as e:
        dafilter.DelayedEnv(model=bytes(corrupt))
    assert "CRC mismatch" in str(e.value) and "CRC mismatch" in cli_error("--model", str(tmp_path / "bad.blob"))
    with pytest.raises(ValueError, match="observation 'pixels'"):
        dafilter.DelayedEnv(observation="pixels")

    env = gym.make("dafilter/HalfCheetah-v5", observation="newest")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action 1 is not finite"):
        env.step(np.array([0, np.nan, 0, 0, 0, 0], np.float32))
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(5, np.float32))
    env.step(np.zeros(6, np.float32))  # the episode goes on after a refused action
    with pytest.raises(ValueError, match="features of length 3"):
        dafilter._dafilter.Policy(blob).act([0.0] * 3)
    with pytest.raises(ValueError, match=r"features of shape \(3,\)"):
        dafilter.Policy().act(np.zeros(3, np.float32))


def test_vector_envs_step_copies_in_process_and_in_subprocesses():
    # The first copy has a frame from tick 0, the second none before tick 3: the infos keep
    # their types, so the vector envs can stack them.
    for kind in ("newest", "belief"):
        makers = [
            lambda d=d: gym.make("dafilter/Hopper-v5", observation=kind, delay=d)
            for d in ("fixed:0", "fixed:3")
        ]
        kinds = (gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv, dafilter.ThreadVectorEnv)
        for vec in (k(makers) for k in kinds):
            obs, _ = vec.reset(seed=[1, 2])
            assert obs.shape[0] == 2 and not np.array_equal(obs[0], obs[1])
            for _ in range(12):
                obs, r, term, trunc, info = vec.step(np.zeros((2, 3), np.float32))
            assert r.shape == (2,) and info["newest_age"].shape == (2,)
            vec.close()


def test_rgb_array_renders_the_plant_and_the_beliefs_ghost():
    frames = {}
    for kind in ("newest", "belief"):
        env = gym.make("dafilter/HalfCheetah-v5", observation=kind, delay="fixed:2",
                       render_mode="rgb_array", width=96, height=64)
        env.reset(seed=0)
        for _ in range(5):
            env.step(np.zeros(6, np.float32))
        frames[kind] = env.render()
        assert frames[kind].shape == (64, 96, 3) and frames[kind].dtype == np.uint8
        assert frames[kind].std() > 0
        env.close()
    # The same plant state; the belief's ghost (the shipped blob has a decoder) is drawn too.
    assert not np.array_equal(frames["newest"], frames["belief"])


def test_the_docs_training_example_runs_and_repeats():
    import runpy

    example = runpy.run_path(str(ROOT / "firmware-sim/python/examples/train_linear.py"))
    a = example["train"](iterations=2, candidates=4, ticks=40, seed=3)
    b = example["train"](iterations=2, candidates=4, ticks=40, seed=3)
    assert a[1] == b[1] and np.array_equal(a[0], b[0])


def test_the_thread_vector_env_is_the_sync_one_bit_for_bit_across_autoresets():
    make = lambda: gym.make("dafilter/Hopper-v5", observation="belief", delay="uniform:0:5", time_limit=30)
    sync, threads = gym.vector.SyncVectorEnv([make] * 3), dafilter.ThreadVectorEnv([make] * 3)
    a, b = sync.reset(seed=[4, 5, 6]), threads.reset(seed=[4, 5, 6])
    assert np.array_equal(a[0], b[0])
    rng = np.random.default_rng(0)
    for t in range(70):  # past two time limits: autoresets included
        act = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
        x, y = sync.step(act), threads.step(act)
        for u, v in zip(x[:4], y[:4]):
            assert np.array_equal(u, v), t
        assert np.array_equal(x[4]["tick"], y[4]["tick"])
    sync.close()
    threads.close()
