"""DA-Filter's CAN-delayed MuJoCo tasks and delay filter as gymnasium environments.

Every task of firmware-sim is registered as ``dafilter/<GymId>`` (``dafilter/HalfCheetah-v5``,
``dafilter/Hopper-v5-pos`` for the variant without velocities, ...)::

    import gymnasium as gym
    import dafilter  # registers the environments

    env = gym.make("dafilter/HalfCheetah-v5", delay="can:125k:load=0.8", observation="belief")
    obs, info = env.reset(seed=0)
    policy = dafilter.Policy()            # the shipped blob's actor
    obs, reward, terminated, truncated, info = env.step(policy.act(obs))

The plant, the bus and the filter are firmware-sim's and filter-core's own code, in process
(no subprocess, no files); see docs/python.md.
"""

from dafilter._dafilter import gym_id, shipped_blob, task_names
from dafilter.envs import DelayedEnv, Policy, read_model
from dafilter.vector import ThreadVectorEnv

__all__ = [
    "DelayedEnv",
    "Policy",
    "ThreadVectorEnv",
    "env_ids",
    "gym_id",
    "read_model",
    "shipped_blob",
    "task_names",
]


def env_ids():
    """The registered environment ids, one per task."""
    return [_env_id(t) for t in task_names()]


def _env_id(task):
    suffix = "-pos" if task.endswith("-pos") else ""
    return f"dafilter/{gym_id(task)}{suffix}"


def _register():
    import gymnasium

    for task in task_names():
        env_id = _env_id(task)
        if env_id not in gymnasium.registry:
            # No TimeLimit wrapper: the plant truncates at the task's own limit (gymnasium's
            # max_episode_steps), as firmware-sim's closed loop does.
            gymnasium.register(id=env_id, entry_point="dafilter.envs:DelayedEnv", kwargs={"task": task})


_register()
