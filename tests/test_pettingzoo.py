"""The task as a PettingZoo ParallelEnv, checked by PettingZoo's own API test."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from flock_torchrl.envs import FlockingEnv
from flock_torchrl.envs.pettingzoo import FlockingParallelEnv
from flock_torchrl.policies import make_policy
from flock_torchrl.rollout import layouts_td
from flock_torchrl.task import TaskConfig


def test_passes_the_parallel_api_test():
    parallel_api_test(FlockingParallelEnv(), num_cycles=200)


def test_same_seed_same_episodes():
    parallel_seed_test(FlockingParallelEnv)


def test_agents_leave_when_they_arrive_crash_or_run_out_of_time():
    env = FlockingParallelEnv(max_steps=20)
    obs, _ = env.reset(seed=3)
    assert env.agents == [f"uav_{i}" for i in range(6)] and set(obs) == set(env.agents)
    steps = 0
    while env.agents:
        acting = list(env.agents)
        obs, rewards, terms, truncs, infos = env.step({a: np.array([1.0, 0.0]) for a in acting})
        assert set(obs) == set(rewards) == set(terms) == set(truncs) == set(acting)
        gone = {a for a in acting if terms[a] or truncs[a]}
        assert set(env.agents) == set(acting) - gone
        steps += 1
    assert steps == 20  # flying straight for 20 steps arrives nowhere: truncated


def test_flies_the_same_episode_as_flockingenv():
    """A controller through the PettingZoo view and through FlockingEnv: the same states."""
    task = TaskConfig()
    layout = layouts_td(task, 1, 11)
    policy = make_policy("apf_spread", task)
    batched = FlockingEnv(num_envs=1, task=task)
    td = batched.reset(layout.clone(), set_state=True)
    view = FlockingParallelEnv(task=task)
    view.reset(options={"layout": layout.clone()})
    for _ in range(30):
        td = policy(td)
        actions = td.get(("agents", "action"))[0]
        view.step({a: actions[i].numpy() for i, a in enumerate(view.possible_agents)
                   if a in view.agents})
        td = batched.step(td).get("next")
        assert torch.equal(view._td.get(("agents", "pos")), td.get(("agents", "pos")))


def test_renders_the_scene_as_an_rgb_array():
    env = FlockingParallelEnv(render_mode="rgb_array", render_size=200)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (200, 200, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # obstacles, target and UAVs drawn
    with pytest.raises(ValueError, match="human"):
        FlockingParallelEnv(render_mode="human")
