"""The task as a VMAS scenario: same layouts, observations and rules as FlockingEnv."""

import pytest
import torch
import vmas
from tensordict.nn import TensorDictModule

from flock_torchrl.envs import FlockingEnv
from flock_torchrl.envs.vmas_scenario import FlockingScenario, fly_in_vmas
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.policies import make_policy
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.task import TaskConfig


class Straight(torch.nn.Module):
    """Full speed, no turn: the one command both motion models execute alike."""

    def forward(self, status):
        return torch.stack((torch.ones_like(status, dtype=torch.float32),
                            torch.zeros_like(status, dtype=torch.float32)), dim=-1)


def straight_policy():
    return TensorDictModule(Straight(), in_keys=[("agents", "status")],
                            out_keys=[("agents", "action")])


def test_make_env_steps_the_scenario_with_the_task_observation():
    env = vmas.make_env(FlockingScenario(), num_envs=4, continuous_actions=True, seed=0)
    obs = env.reset()
    assert len(obs) == 6 and obs[0].shape == (4, 47)
    for _ in range(5):
        obs, rewards, dones, infos = env.step([env.get_random_action(a) for a in env.agents])
    assert rewards[0].shape == (4,) and dones.shape == (4,)
    assert set(infos[0]) == {"status", "has_collided"}


def test_flying_straight_gives_flockingenv_states_and_statuses():
    task = TaskConfig()
    layouts = layouts_td(task, 16, 7)
    in_vmas = fly_in_vmas(straight_policy(), task, layouts)
    native = fly_episodes(FlockingEnv(num_envs=16, task=task), straight_policy(), layouts)
    assert torch.allclose(in_vmas["agents", "pos"], native["agents", "pos"], atol=1e-4)
    assert torch.equal(in_vmas["agents", "status"], native["agents", "status"])


def test_a_turning_controller_shows_the_motion_model_gap():
    """apf_spread turns hard near obstacles, where VMAS's diff drive (velocity along the old
    heading) departs from the task's motion: the same layouts, measurably different paths."""
    task = TaskConfig()
    layouts = layouts_td(task, 16, 1_000_000)
    policy = make_policy("apf_spread", task)
    in_vmas = evaluate_metrics(fly_in_vmas(policy, task, layouts), task)
    native = evaluate_metrics(fly_episodes(FlockingEnv(num_envs=16, task=task), policy,
                                           layouts), task)
    assert native["F1_arrival_rate"]["mean"] >= 0.9
    assert in_vmas["F5_travel_distance"]["mean"] != native["F5_travel_distance"]["mean"]


def test_a_tracks_policy_is_refused_before_flying():
    task = TaskConfig()
    with pytest.raises(ValueError, match="neighbour_history='tracks'"):
        fly_in_vmas(straight_policy(), task, layouts_td(task, 2, 0),
                    neighbour_history="tracks")
