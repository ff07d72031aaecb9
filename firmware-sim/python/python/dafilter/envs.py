"""The gymnasium environment around firmware-sim's closed loop, and the blob's actor."""

import os

import gymnasium
import numpy as np
from gymnasium import spaces

from dafilter import _dafilter

OBSERVATIONS = ("frames", "newest", "belief")
# Emission ticks and ages are integers; the spaces bound them far beyond any episode.
_TICK_MAX = 2**31 - 1


def read_model(model):
    """A blob's bytes from ``model``: ``None`` (the shipped one), bytes, or a file path."""
    if model is None or isinstance(model, (bytes, bytearray, memoryview)):
        return None if model is None else bytes(model)
    if isinstance(model, (str, os.PathLike)):
        with open(model, "rb") as f:
            return f.read()
    raise TypeError(f"model: a blob's path or bytes, not {type(model).__name__}")


def _f32(b):
    return np.frombuffer(b, dtype="<f4").astype(np.float32)


class DelayedEnv(gymnasium.Env):
    """One of firmware-sim's tasks with its observations delayed by a bus or a delay law.

    Arguments (all keywords with ``gymnasium.make``):

    - ``task``: firmware-sim's task name (``half-cheetah``, ``hopper-pos``, ...).
    - ``delay``: any spec ``firmware-sim run --delay`` takes: ``fixed:N``, ``uniform:A:B``,
      ``gauss:MU:SIGMA``, a CAN preset (``can:125k:load=0.8:offset=0.25``), a bus TOML file
      (``can:bus.toml``), a DBC network (``can:net.dbc[:map=net.map.toml]``).
    - ``max_delay``: the window D in ticks (frames later than D are useless to the filter).
    - ``observation``: ``"frames"`` (what arrived this tick, with emission ticks and a mask),
      ``"newest"`` (the newest frame received so far and its age), ``"belief"`` (the delay
      filter's features from the blob).
    - ``model``: a blob (path or bytes) trained by host-train; ``None``: for ``"belief"`` the
      task's shipped blob (HalfCheetah), else firmware-sim's random-weight one (as
      ``firmware-sim run`` without ``--model``); the other kinds then run no filter.
    - ``force``: run a blob trained on another task of the same sizes.
    - ``action_noise``: Gaussian noise of this variance on the normalised action before the
      plant; ``step_budget``: the filter's model steps per tick; ``time_limit``: end episodes
      sooner than the task's limit.
    - ``render_mode``: ``"rgb_array"`` gives the frames ``run --video`` draws.

    Actions are normalised to [-1, 1] (the blob's bounds map them to actuator units, as on the
    device). ``info`` carries the tick, the bus figures of the tick (frames arrived, taken by
    the filter, too late, the newest frame's age) and, with a filter, its health.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        task="half-cheetah",
        delay="uniform:0:10",
        max_delay=10,
        observation="belief",
        model=None,
        force=False,
        action_noise=None,
        step_budget=None,
        time_limit=None,
        render_mode=None,
        width=480,
        height=320,
    ):
        if observation not in OBSERVATIONS:
            raise ValueError(
                f"observation {observation!r}: use frames (what arrived this tick), newest "
                "(the newest frame and its age) or belief (the filter's features)"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: None or 'rgb_array'")
        self._core = _dafilter.Core(
            task,
            delay,
            int(max_delay),
            observation,
            read_model(model),
            bool(force),
            None if action_noise is None else float(action_noise),
            None if step_budget is None else int(step_budget),
            None if time_limit is None else int(time_limit),
        )
        self.task = self._core.task
        self.delay = delay
        self.max_delay = int(max_delay)
        self.observation = observation
        self.render_mode = render_mode
        self._size = (int(width), int(height))
        self._renderer = None
        self._started = False
        self.metadata = dict(self.metadata, render_fps=round(1.0 / self._core.dt))
        n, a = self._core.obs_len, self._core.act_len
        self.action_space = spaces.Box(-1.0, 1.0, (a,), np.float32)
        k = self.max_delay + 1
        if observation == "frames":
            self.observation_space = spaces.Dict(
                {
                    "obs": spaces.Box(-np.inf, np.inf, (k, n), np.float32),
                    "tick": spaces.Box(0, _TICK_MAX, (k,), np.int64),
                    "age": spaces.Box(0, _TICK_MAX, (k,), np.int64),
                    "mask": spaces.MultiBinary(k),
                }
            )
        elif observation == "newest":
            # The frame, then its age in ticks (-1 before any frame has arrived).
            self.observation_space = spaces.Box(-np.inf, np.inf, (n + 1,), np.float32)
        else:
            self.observation_space = spaces.Box(-np.inf, np.inf, (self._core.features_len,), np.float32)

    def _observe(self, o):
        tick = o["tick"]
        n = self._core.obs_len
        info = {
            "tick": tick,
            "arrived": len(o["frames"]),
            "accepted": o["accepted"],
            "late": o["late"],
            # -1 before any frame has arrived (every value keeps its type from tick to tick,
            # as gymnasium's vector environments stack them into arrays).
            "newest_age": -1 if o["newest"] is None else tick - o["newest"][0],
        }
        if o["health"] is not None:
            health = dict(o["health"])
            if health["surprise"] is None:
                # A KL divergence is never negative: -1 says none yet (NaN would not equal
                # itself, and gymnasium's check of same seed, same info would fail).
                health["surprise"] = -1.0
            info["health"] = health
        if self.observation == "frames":
            k = self.max_delay + 1
            frames = sorted(o["frames"], key=lambda f: -f[0])  # newest first
            info["frames_dropped"] = max(0, len(frames) - k)
            obs = {
                "obs": np.zeros((k, n), np.float32),
                "tick": np.zeros(k, np.int64),
                "age": np.zeros(k, np.int64),
                "mask": np.zeros(k, np.int8),
            }
            for i, (t, values) in enumerate(frames[:k]):
                obs["obs"][i] = _f32(values)
                obs["tick"][i] = t
                obs["age"][i] = tick - t
                obs["mask"][i] = 1
        elif self.observation == "newest":
            obs = np.zeros(n + 1, np.float32)
            if o["newest"] is None:
                obs[n] = -1.0
            else:
                obs[:n] = _f32(o["newest"][1])
                obs[n] = tick - o["newest"][0]
        else:
            obs = _f32(o["features"])
        return obs, info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is None and not self._started:
            # gymnasium's convention: an unseeded first reset draws its seed (an unseeded
            # later one is the next episode of the same seed, as firmware-sim run's).
            seed = int(self.np_random.integers(2**63 - 1))
        self._started = True
        return self._observe(self._core.reset(None if seed is None else int(seed)))

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(
                f"an action of shape {a.shape}; {self.task} takes {self.action_space.shape}"
            )
        o, reward, terminated, truncated, command = self._core.step(a.tolist())
        obs, info = self._observe(o)
        info["command"] = command  # the actuator units the plant got
        return obs, reward, terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = _dafilter.Renderer(self.task, *self._size)
        w, h = self._size
        # The plant and, with a filter whose blob has a decoder, the belief as run --video's
        # translucent blue ghost.
        rgb = self._renderer.render(self._core.qpos(), self._core.belief_qpos())
        return np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3).copy()

    def close(self):
        self._renderer = None


class Policy:
    """A blob's actor as the firmware runs it: ``act(features)`` is the normalised mean
    action on the belief features (``observation="belief"``)."""

    def __init__(self, model=None, task="half-cheetah"):
        blob = read_model(model)
        if blob is None:
            blob = _dafilter.shipped_blob(task)
            if blob is None:
                raise ValueError(f"{task} has no shipped blob; pass one trained by host-train")
        self._policy = _dafilter.Policy(blob)

    @property
    def features_len(self):
        return self._policy.features_len

    def act(self, features):
        f = np.asarray(features, dtype=np.float32)
        if f.shape != (self._policy.features_len,):
            raise ValueError(
                f"features of shape {f.shape}, the blob's model has ({self._policy.features_len},)"
            )
        return np.asarray(self._policy.act(f.tolist()), dtype=np.float32)
