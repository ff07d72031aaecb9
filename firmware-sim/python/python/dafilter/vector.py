"""A gymnasium vector environment whose copies step in threads.

dafilter's step releases the GIL while the plant, the bus and the filter run, so copies in
threads step side by side on separate cores, in one process: no pipes, no pickling, no
shared-memory copies (gymnasium's ``AsyncVectorEnv`` pays those in its main process on every
step). The results are ``SyncVectorEnv``'s, bit for bit: the same copies, the same autoreset.
"""

from concurrent.futures import ThreadPoolExecutor
from copy import deepcopy

import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import concatenate, iterate


class ThreadVectorEnv(SyncVectorEnv):
    """``SyncVectorEnv`` with each copy's ``step`` (and autoreset) in its own thread.

    ``ThreadVectorEnv([lambda: gym.make("dafilter/HalfCheetah-v5", ...)] * 2)``; the arguments
    are ``SyncVectorEnv``'s.
    """

    def __init__(self, env_fns, **kwargs):
        super().__init__(env_fns, **kwargs)
        self._pool = ThreadPoolExecutor(max_workers=max(1, len(self.envs)))

    def _one(self, i, action):
        env = self.envs[i]
        if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset_envs[i]:
            obs, info = env.reset()
            return obs, 0.0, False, False, info, None
        if self.autoreset_mode == AutoresetMode.DISABLED:
            assert not self._autoreset_envs[i], f"{self._autoreset_envs=}"
        obs, reward, terminated, truncated, info = env.step(action)
        final = None
        if self.autoreset_mode == AutoresetMode.SAME_STEP and (terminated or truncated):
            final = {"final_obs": obs, "final_info": info}
            obs, info = env.reset()
        return obs, reward, terminated, truncated, info, final

    def step(self, actions):
        actions = list(iterate(self.action_space, actions))
        results = list(self._pool.map(self._one, range(self.num_envs), actions))
        infos = {}
        for i, (obs, reward, terminated, truncated, info, final) in enumerate(results):
            self._env_obs[i] = obs
            self._rewards[i] = reward
            self._terminations[i] = terminated
            self._truncations[i] = truncated
            if final is not None:
                infos = self._add_info(infos, final, i)
            infos = self._add_info(infos, info, i)
        self._observations = concatenate(self.single_observation_space, self._env_obs, self._observations)
        self._autoreset_envs = np.logical_or(self._terminations, self._truncations)
        return (
            deepcopy(self._observations) if self.copy else self._observations,
            np.copy(self._rewards),
            np.copy(self._terminations),
            np.copy(self._truncations),
            infos,
        )

    def close_extras(self, **kwargs):
        self._pool.shutdown(wait=True)
        super().close_extras(**kwargs)
