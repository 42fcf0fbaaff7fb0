import dataclasses
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from flock_torchrl import CONF_DIR
from flock_torchrl.algorithms.ddpg import outside_spared
from flock_torchrl.checkpoint import (find_checkpoint, load_trained_policy, read_algorithm_state,
                                      read_saved_config, read_saved_counters, restore)
from flock_torchrl.config import (LOGGER_MODULES, TrainConfigError, resumed_config,
                                  train_config_from_hydra)
from flock_torchrl.evaluate import EvalConfig, EvalConfigError, evaluate
from flock_torchrl.experiment import Experiment, TrainingDivergedError
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.envs.layout import present_obstacles
from flock_torchrl.metrics import evaluate_metrics
from flock_torchrl.policies import make_policy
from flock_torchrl.rollout import fly_episodes, layouts_td, mixed_layouts_td
from flock_torchrl.task import TaskConfig
from flock_torchrl.train import run

TINY = ["env.num_envs=8", "experiment.total_frames=1024", "experiment.frames_per_batch=128",
        "experiment.warmup_frames=256", "experiment.updates_per_batch=2",
        "experiment.batch_size=64", "experiment.buffer_size=4000",
        "experiment.eval_every_frames=512", "experiment.eval_episodes=4",
        "experiment.checkpoint_every_frames=512", "experiment.final_eval=false",
        "experiment.max_wall_minutes=null", "experiment.eval_on=training"]


def train_config(*overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return train_config_from_hydra(compose("config", overrides=TINY + list(overrides)))


def parameters(experiment):
    return experiment.algorithm.loss.state_dict()


# ---------------------------------------------------------------- configs
@pytest.mark.parametrize("group, options", [
    ("env", ["flocking"]), ("algo", ["bcddpg", "ddpg"]),
    ("experiment", ["default", "quick", "paper", "m8_averaged", "m6_penalty", "m6_margin",
                    "m6_margin_rule", "m6_averaged_margin_rule"]),
    ("logger", ["csv", "tensorboard", "wandb"]),
])
def test_every_config_group_composes(group, options):
    for option in options:
        with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
            composed = compose("config", overrides=[f"{group}={option}"])
        missing = [b for b in composed.logger.backends
                   if b in LOGGER_MODULES and importlib.util.find_spec(LOGGER_MODULES[b]) is None]
        if missing:  # named before any work, not when the logger is built
            with pytest.raises(TrainConfigError, match=f"{missing[0]} needs the package"):
                train_config_from_hydra(composed)
            continue
        assert train_config_from_hydra(composed).experiment.total_frames > 0


@pytest.mark.parametrize("algo", ["bcddpg", "ddpg"])
def test_m8_averaged_preset_sets_the_recipe(algo):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = train_config_from_hydra(compose("config", overrides=["experiment=m8_averaged",
                                                                   f"algo={algo}"]))
    assert cfg.env.n_obstacles == 8 and cfg.algo_name == algo
    assert (cfg.algo["action_penalty_free"], cfg.algo["policy_average_tau"]) == (2.0, 0.001)
    assert cfg.experiment.total_frames == 2_000_000


def test_m6_penalty_preset_equals_the_recipe_s_overrides():
    recipe = ["experiment=m8_averaged", "env.n_obstacles=6", "algo.network.coupler_widths=[256,256]",
              "algo.proposal_penalty=0.01"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        preset = train_config_from_hydra(compose("config", overrides=["experiment=m6_penalty"]))
        spelled_out = train_config_from_hydra(compose("config", overrides=recipe))
    assert preset == spelled_out
    assert preset.env.n_obstacles == 6 and preset.algo["proposal_penalty"] == 0.01
    assert list(preset.algo["network"]["coupler_widths"]) == [256, 256]


def test_m6_margin_preset_is_m6_penalty_with_the_margin_the_study_trained_with():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        preset = train_config_from_hydra(compose("config", overrides=["experiment=m6_margin"]))
        spelled_out = train_config_from_hydra(compose(
            "config", overrides=["experiment=m6_penalty", "env.collision_margin=0.005"]))
        study = train_config_from_hydra(compose(
            "config", overrides=["experiment=m6_penalty", "+env.task.d1=0.025",
                                 "+env.task.d3=0.025"]))
    assert preset == spelled_out
    assert preset.env.training_task() == study.env.training_task()
    assert preset.algo == study.algo and preset.experiment == study.experiment


@pytest.mark.parametrize("preset, spelled_out", [
    ("m6_margin_rule", ["experiment=m6_margin", "experiment.restart_without_onset_frames=610000"]),
    ("m6_averaged_margin_rule", ["algo=ddpg", "experiment=m8_averaged", "env.n_obstacles=6",
                                 "env.collision_margin=0.005",
                                 "experiment.restart_without_onset_frames=610000"]),
])
def test_rule_presets_equal_the_fresh_seed_test_s_commands(preset, spelled_out):
    algo = [o for o in spelled_out if o.startswith("algo=")]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        from_preset = train_config_from_hydra(compose("config",
                                                      overrides=[f"experiment={preset}", *algo]))
        from_command = train_config_from_hydra(compose("config", overrides=spelled_out))
    assert from_preset == from_command
    assert from_preset.experiment.restart_without_onset_frames == 610000
    assert from_preset.env.collision_margin == 0.005 and from_preset.env.n_obstacles == 6


# both recipes add the kept actor's choice of the planned tests of T1 and T2
# (results/recipes/prereg_t1_evalonprotocol.md, prereg_t2_evalonprotocol.md) to the fresh-seed
# test's presets
@pytest.mark.parametrize("algo, preset", [("bcddpg", "m6_margin_rule"),
                                          ("ddpg", "m6_averaged_margin_rule")])
def test_the_main_job_trains_the_fresh_seed_test_s_recipe(algo, preset):
    choice = ["experiment.eval_on=protocol", "experiment.eval_episodes=240"]
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        def composed(*overrides):
            return train_config_from_hydra(compose("config", overrides=[f"algo={algo}",
                                                                         *overrides]))
        main, tested = composed(), composed(f"experiment={preset}", *choice)
        r200 = composed("experiment=r200")
        quick, paper = composed("experiment=quick"), composed("experiment=paper")
    assert main == tested
    assert (quick.algo, quick.env) == (main.algo, main.env)
    assert quick.experiment.restart_without_onset_frames == 610000  # past quick's 40k frames
    assert (quick.experiment.eval_on, quick.experiment.eval_episodes) == ("protocol", 50)
    assert r200.experiment == dataclasses.replace(
        main.experiment, restart_without_onset_frames=None, eval_on="training", eval_episodes=100)
    assert (r200.env.collision_margin, r200.algo["policy_average_tau"]) == (0.0, 0.0)
    assert r200.algo["network"]["coupler_widths"] == [128, 128]
    assert (paper.env.collision_margin, paper.algo["action_penalty_free"]) == (0.0, 0.0)


@pytest.mark.parametrize("overrides", [["algo=td3"], ["algo=maddpg"],
                                       ["algo=ddpg", "algo.actor=mlp", "env=vmas_navigation"]])
def test_other_algorithms_and_envs_get_no_recipe(overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        default = train_config_from_hydra(compose("config", overrides=overrides))
        r200 = train_config_from_hydra(compose("config", overrides=[*overrides,
                                                                    "experiment=r200"]))
    assert default == r200 and default.experiment.restart_without_onset_frames is None


def test_paper_preset_uses_table_one():
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = train_config_from_hydra(compose("config", overrides=["experiment=paper"]))
    exp = cfg.experiment
    assert (exp.actor_lr, exp.critic_lr, exp.gamma, exp.tau) == (1e-3, 5e-3, 0.9, 0.01)
    assert (exp.buffer_size, exp.batch_size) == (100_000, 500)
    assert cfg.algo["network"]["activation"] == "sigmoid"
    assert cfg.env.task_config().rewards.approach == 100.0


@pytest.mark.parametrize("override, named", [
    ("env.num_envs=0", "env.num_envs"), ("experiment.frames_per_batch=100", "frames_per_batch"),
    ("experiment.gamma=1.5", "gamma"), ("experiment.actor_lr=-1", "actor_lr"),
    ("seed=1000000", "seed"), ("+algo.wings=2", "wings"), ("algo.actor=cnn", "algo.actor"),
    ("algo.network.activation=swish", "activation='swish'"), ("env.n_agents=0", "n_agents"),
    ("algo.network.critic_activation=gelu", "critic_activation='gelu'"),
    ("algo.network.sub_actor_squash=maybe", "sub_actor_squash=.maybe"),
    ("algo.network.egocentric=2", "egocentric=2"),
    ("algo.network.obstacle_encoder=pooled", "obstacle_encoder=.pooled"),
    ("env.neighbour_history=stack", "neighbour_history=.stack"),
    ("experiment.final_eval_compare=[nope]", "nope"), ("logger.backends=[paper]", "logger"),
    ("algo._target_=flock_torchrl.task.TaskConfig", "Algorithm"),
    ("experiment.batch_size=lots", "batch_size"), ("experiment.stop_after_frames=0", "stop_after"),
    ("experiment.stop_without_arrival_frames=0", "stop_without_arrival_frames=0"),
    ("env=vmas_navigation algo.actor=mlp experiment.stop_without_arrival_frames=10",
     "counts the arrivals of env.kind=flocking only, not 'vmas'"),
    ("experiment.restart_without_onset_frames=0", "restart_without_onset_frames=0 must be"),
    ("experiment.restart_without_onset_frames=256",
     "restart_without_onset_frames=256 comes before the first periodic evaluation"),
    ("experiment.restart_without_onset_frames=512 experiment.onset_f1=0", "onset_f1=0.0"),
    ("experiment.restart_without_onset_frames=512 experiment.max_restarts=0", "max_restarts=0"),
    ("seed=950000 experiment.restart_without_onset_frames=512",
     "attempt 1 would train with seed 1050000, not below 1000000"),
    ("seed=950000", "attempt 1 would train with seed 1050000, not below 1000000 .experiment."
                    "restart_without_onset_frames=null restarts never"),
    ("env=vmas_navigation algo.actor=mlp experiment.restart_without_onset_frames=512",
     "watches the flocking task's F1; env.kind=vmas has none"),
    ("experiment.select_best_max_f7=0", "select_best_max_f7=0.0 must be a finite distance"),
    ("env=vmas_navigation algo.actor=mlp experiment.select_best_max_f7=0.05",
     "select_best_max_f7=0.05 reads the flocking task's F7; env.kind=vmas has none"),
    ("experiment.eval_on=validation",
     "eval_on='validation' must be one of training, task, protocol"),
    ("experiment.eval_on=protocol experiment.eval_episodes=100",
     "eval_episodes=100 must be a multiple of the 6 counts of experiment.final_eval_obstacles="
     r"\[5, 6, 7, 8, 9, 10\] with experiment.eval_on=protocol"),
    ("experiment.eval_on=protocol experiment.final_eval_obstacles=[]",
     "eval_episodes=4 must be a multiple of the 0 counts"),
    ("experiment.select_best_min_f1=0.1",
     "select_best_min_f1=0.1 qualifies experiment.select_best_max_f7, which is null"),
    ("experiment.select_best_max_f7=0.05 experiment.select_best_min_f1=1.5",
     "select_best_min_f1=1.5 must be in .0, 1. or null"),
    ("algo.noise_sigma_end=0.9", "noise_sigma_end"),
    ("algo.action_penalty_free=-1", "action_penalty_free"),
    ("algo.action_penalty_slow_free=-1", "action_penalty_slow_free=-1 must be >= 0 or null"),
    ("algo.action_penalty_slow_free=0 +env.task.action_mode=force",
     "action_penalty_slow_free=0 treats action 0 as the speed of the flocking task's heading "
     "mode; here env.kind='flocking', action_mode='force'"),
    ("algo.proposal_penalty=-1", "proposal_penalty"),
    ("experiment.lr_end_fraction=1.5", "lr_end_fraction"),
    ("algo.policy_average_tau=2", "policy_average_tau"),
    ("experiment.collector_workers=0", "collector_workers"),
    ("experiment.collector_workers=3", "collector_workers x env.num_envs"),
    ("env.kind=gym", "env.kind"), ("env=vmas_navigation", "algo.actor=bcddpg"),
    ("init_from=/no/such/run", "init_from"), ("+env.task.velocity_lag=0", "velocity_lag"),
    ("env.collision_margin=-0.01", "collision_margin=-0.01 must be a finite number >= 0"),
    ("env.collision_margin=0.03",
     "collision_margin=0.03: task parameter d1=0.05 must be <= d2 = 0.04"),
    ("env=vmas_navigation algo.actor=mlp env.collision_margin=0.01",
     "collision_margin=0.01 widens the flocking task's collision distances"),
    ("experiment.max_grad_norm=-1", "max_grad_norm=-1.0 must be > 0 or null"),
    ("experiment.warmup_frames=2048", "warmup_frames=2048 is above experiment.total_frames=1024"),
    ("experiment.buffer_size=32", "buffer_size=32 is below experiment.batch_size=64"),
    ("algo=mappo experiment=ppo experiment.buffer_size=100",
     "buffer_size=100 is below experiment.frames_per_batch=128: mappo would drop"),
    ("experiment.max_wall_minutes=nan", "max_wall_minutes=nan must be null or a number"),
    ("+env.task.n_agents=3", "env.task.n_agents=3: set env.n_agents instead"),
    ("+env.task.dt=abc", "dt='abc' must be a finite number"),
    ("+env.task.dt=inf", "dt=inf must be a finite number"),
    ("+env.task.max_steps=2.5", "max_steps=2.5 must be an integer"),
    ("env.task.rewards.approach=nan", "rewards.approach=nan must be a finite number"),
    ("algo.noise_sigma_init=abc", "algo.noise_sigma_init='abc' must be a number"),
    ("algo.reward_scale=abc", "algo.reward_scale='abc' must be a number"),
    ("algo.network.coupler_widths=[0]", "coupler_widths=.0.: every width must be >= 1"),
    ("algo.network.sub_actor_widths=3", "sub_actor_widths=3 must be a list of integers"),
    ("algo.network.final_layer_init=-5", "final_layer_init=-5 must be > 0 or null"),
    ("device=foo", "device='foo' is not a torch device"),
    ("experiment.final_eval=true experiment.final_eval_obstacles=[]",
     "final evaluation .* n_obstacles=.. must be"),
    ("experiment.final_eval=true experiment.final_eval_obstacles=[50]", "final evaluation .* M=50"),
    ("experiment.final_eval=true ddpg_checkpoint=/no/such/run", "ddpg_checkpoint='/no/such/run'"),
])
def test_bad_training_settings_are_named(override, named):
    with pytest.raises(TrainConfigError, match=named):
        train_config(*override.split())


# ---------------------------------------------------------------- learning
# the settings without the main job's recipe: its weight-averaged actor (tau 0.001) moves too
# little in 20k frames to fly what the actor learned
EASY = ["experiment=r200", "env.n_agents=1", "env.n_obstacles=0", "env.num_envs=32",
        "+env.task.start_target_distance_min=0.5", "+env.task.start_target_distance_max=0.6",
        "+env.task.max_steps=60", "experiment.total_frames=20000",
        "experiment.frames_per_batch=512", "experiment.warmup_frames=1024",
        "experiment.batch_size=128", "experiment.updates_per_batch=8",
        "experiment.buffer_size=100000", "experiment.eval_every_frames=1000000",
        "experiment.checkpoint_every_frames=1000000", "algo.noise_anneal_fraction=0.8"]


def arrival_rate(policy, task, layouts, history_length=4):
    env = with_neighbour_history(FlockingEnv(num_envs=layouts.shape[0], task=task),
                                 history_length)
    return evaluate_metrics(fly_episodes(env, policy, layouts), task)["F1_arrival_rate"]["mean"]


def assert_learns_the_easy_task(experiment):
    """Train `experiment`; its policy must arrive >= 80 % and 50 points above the random one."""
    experiment.train()
    task = experiment.eval_task
    layouts = layouts_td(task, 64, 2_000_000)
    learned = arrival_rate(experiment.algorithm.policy, task, layouts)
    random = arrival_rate(make_policy("random", task), task, layouts)
    assert learned >= 0.8 and learned > random + 0.5, (learned, random)


@pytest.mark.parametrize("algo", ["bcddpg", "ddpg"])
def test_short_training_learns_to_reach_the_target_on_an_easy_task(algo, tmp_path):
    assert_learns_the_easy_task(Experiment(train_config(*EASY, f"algo={algo}"), tmp_path))


# ---------------------------------------------------------------- the loop
@pytest.mark.parametrize("algo", ["bcddpg", "ddpg"])
def test_tiny_training_writes_logs_checkpoints_and_policy(algo, tmp_path):
    stats = Experiment(train_config(f"algo={algo}"), tmp_path).train()
    assert stats["frames"] == 1024 and stats["updates"] > 0
    assert (tmp_path / "policy.pt").exists()
    assert find_checkpoint(tmp_path).name == "checkpoint-000000001024"
    assert (tmp_path / "logs" / "train" / "scalars" / "loss_value.csv").exists()
    assert (tmp_path / "logs" / "train" / "scalars" / "eval" / "F1_arrival_rate.csv").exists()


def _trained_preactivations(tmp_path, *overrides):
    """A tiny trained run's algorithm, a replay sample and its actor's pre-tanh actions."""
    experiment = Experiment(train_config("algo.proposal_penalty=0.0", *overrides), tmp_path)
    experiment.train()  # without the proposals' penalty: the action's alone
    algorithm = experiment.algorithm
    torch.manual_seed(0)
    sample = experiment.buffer.sample(64)
    pre = algorithm._actor(sample.select(*algorithm._actor.in_keys, strict=False)).get(
        ("agents", "action_preactivation")).detach()
    return algorithm, sample, pre


def test_action_penalty_spares_pre_activations_within_the_free_range(tmp_path):
    """The penalty is mean(max(|p| - free, 0)^2): 0 and no gradient inside [-free, free]."""
    algorithm, sample, pre = _trained_preactivations(tmp_path, "algo.action_penalty_free=0.5")
    assert pre.abs().max() > 0.05
    gradient = {}
    for free in (0.0, 0.05, float(pre.abs().max())):
        algorithm.config.action_penalty_free = free
        penalty, stats = algorithm._actor_extras(sample)
        weight = algorithm.config.action_penalty
        assert torch.allclose(penalty, weight * (pre.abs() - free).clamp(min=0).pow(2).mean())
        assert torch.allclose(stats["action_preactivation_sq"], pre.pow(2).mean())
        algorithm.actor_optimizer.zero_grad(set_to_none=True)
        penalty.backward()
        gradient[free] = sum(float(p.grad.abs().sum()) for group in
                             algorithm.actor_optimizer.param_groups for p in group["params"]
                             if p.grad is not None)
    assert gradient[0.0] > 0 and gradient[0.05] > 0 and gradient[float(pre.abs().max())] == 0


def test_slow_free_spares_a_range_with_its_own_slow_end_for_the_speed_action(tmp_path):
    """With action_penalty_slow_free the speed pre-activation p_0 is spared in [-slow, free]
    and the steering one in [-free, free]; slow = free is the symmetric penalty. The trained
    actor's penalty is that function of its pre-activations."""
    pre = torch.tensor([[-3.0, -3.0], [-0.5, 0.2], [0.3, 2.5], [2.5, -0.4]])
    # free 2, slow 0.1: speed distances 2.9, 0.4, 0, 0.5; steer 1.0, 0, 0.5, 0
    expected = torch.tensor([2.9, 1.0, 0.4, 0.0, 0.0, 0.5, 0.5, 0.0]).pow(2).mean()
    torch.testing.assert_close(outside_spared(pre, 2.0, 0.1), expected)
    torch.testing.assert_close(outside_spared(pre, 2.0, 2.0), outside_spared(pre, 2.0))
    torch.testing.assert_close(outside_spared(pre, 2.0),
                               torch.tensor([1.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0]).pow(2).mean())
    algorithm, sample, actor_pre = _trained_preactivations(
        tmp_path, "algo.action_penalty_free=0.2", "algo.action_penalty_slow_free=0.0")
    penalty, _ = algorithm._actor_extras(sample)
    torch.testing.assert_close(penalty.detach(), algorithm.config.action_penalty
                               * outside_spared(actor_pre, 0.2, 0.0))
    assert penalty > 0


def test_averaged_policy_is_an_exponential_average_of_the_actor(tmp_path):
    """tau = 1 follows the actor exactly; tau = 0.2 moves off the start without reaching it.
    The average is what is evaluated and saved; the online actor is logged beside it."""
    follow = Experiment(train_config("algo.policy_average_tau=1.0"), tmp_path / "follow")
    follow.train()
    for average, online in zip(follow.algorithm.policy.parameters(),
                               follow.algorithm._actor.parameters()):
        assert torch.equal(average, online)
    slow = Experiment(train_config("algo.policy_average_tau=0.2"), tmp_path / "slow")
    start = [p.clone() for p in slow.algorithm.policy.parameters()]
    slow.train()
    moved = list(slow.algorithm.policy.parameters())
    online = list(slow.algorithm._actor.parameters())
    assert any(not torch.equal(a, b) for a, b in zip(moved, start))
    assert any(not torch.equal(a, b) for a, b in zip(moved, online))
    saved = load_trained_policy(tmp_path / "slow").module.state_dict()
    for name, value in slow.algorithm.policy.state_dict().items():
        assert torch.equal(saved[name], value), name
    scalars = tmp_path / "slow" / "logs" / "train" / "scalars"
    assert (scalars / "eval_online" / "F1_arrival_rate.csv").exists()
    followed = tmp_path / "follow" / "logs" / "train" / "scalars"
    assert ((followed / "eval" / "F1_arrival_rate.csv").read_text()
            == (followed / "eval_online" / "F1_arrival_rate.csv").read_text())


@pytest.mark.parametrize("schedule", [[], ["experiment.lr_end_fraction=0.1"],
                                      ["algo.policy_average_tau=0.05"],
                                      ["env.neighbour_history=tracks"],
                                      ["algo.behaviour_critic_weight=1.0"]],
                         ids=["constant_lr", "falling_lr", "averaged_policy", "tracks",
                              "behaviour_critic"])
def test_resume_is_exact(schedule, tmp_path):
    straight = Experiment(train_config(*schedule), tmp_path / "straight")
    straight.train()
    first = Experiment(train_config(*schedule), tmp_path / "split")
    first.train(stop_after_frames=512)
    second = Experiment(train_config(*schedule), tmp_path / "split")
    restore(second, tmp_path / "split")
    assert second.counters["frames"] == 512
    second.train()
    expected, got = parameters(straight), parameters(second)
    assert expected.keys() == got.keys()
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    for name, value in straight.algorithm.policy.state_dict().items():
        assert torch.equal(value, second.algorithm.policy.state_dict()[name]), name
    if straight.algorithm._behaviour is not None:
        behaviour = (straight.algorithm._behaviour, second.algorithm._behaviour)
        for a, b in zip(*(list(x.critic.parameters()) + list(x.target.parameters())
                          for x in behaviour)):
            assert torch.equal(a, b)
    # the last batch (frame 1024 of 1024) trained at lr_end_fraction of the configured rates
    end = 0.1 if "experiment.lr_end_fraction=0.1" in schedule else 1.0
    for run_ in (straight, second):
        algorithm = run_.algorithm
        assert algorithm.actor_optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * end)
        assert algorithm.critic_optimizer.param_groups[0]["lr"] == pytest.approx(5e-3 * end)


def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    Experiment(train_config(), tmp_path).train(stop_after_frames=512)
    good = find_checkpoint(tmp_path)
    poisoned = Experiment(train_config(), tmp_path)
    restore(poisoned, tmp_path)
    storage = poisoned.buffer.storage._storage
    storage["next", "agents", "reward"].fill_(float("nan"))
    with pytest.raises(TrainingDivergedError, match="loss_value = nan"):
        poisoned.train()
    assert find_checkpoint(tmp_path) == good
    resumed = Experiment(train_config(), tmp_path)
    restore(resumed, tmp_path)
    assert resumed.counters["frames"] == 512


def test_a_run_without_a_training_arrival_stops_with_a_checkpoint(tmp_path, capsys):
    """experiment.stop_without_arrival_frames: 512 frames of 8 episodes are 64 steps each, too
    few for an untrained actor to arrive; the run stops there as on a signal (checkpointed, no
    final evaluation) and a resume, which drops the option unless given again, goes on."""
    cfg = train_config("experiment.stop_without_arrival_frames=512", "experiment.final_eval=true",
                       "experiment.final_eval_episodes=2")
    stats = run(cfg, tmp_path)
    assert stats["stopped_by"] == "no_arrival" and stats["frames"] == 512
    assert stats["train_arrivals"] == 0
    captured = capsys.readouterr()
    assert "no training episode ended with an arrival in 512 frames" in captured.out + captured.err
    assert not (tmp_path / "eval").exists()
    assert find_checkpoint(tmp_path).parent.parent == tmp_path
    resumed = run(train_config(f"resume={tmp_path}"), tmp_path)
    assert resumed["stopped_by"] is None and resumed["frames"] == 1024


# onset_f1=1: no evaluation of an untrained actor (4 episodes) reaches it, so the run restarts
RESTART = ["experiment.restart_without_onset_frames=512", "experiment.onset_f1=1.0"]


@pytest.mark.parametrize("algo", ["bcddpg", "ddpg"])
def test_a_restart_without_onset_trains_as_a_new_run_of_its_seed(algo, tmp_path, capsys):
    """The attempt after a restart at frame 512 of 1024 is `seed=100000
    experiment.total_frames=512` trained from scratch: the same parameters (noise annealing and
    the falling learning rate over the attempt's own frames); the run's frames go on."""
    options = [f"algo={algo}", "experiment.lr_end_fraction=0.1"]
    restarted = Experiment(train_config(*options, *RESTART), tmp_path / "restarted")
    stats = restarted.train()
    assert stats["restarts"] == 1 and stats["attempt_start_frames"] == 512
    assert stats["frames"] == 1024
    captured = capsys.readouterr()
    assert "attempt 1 starts at frame 512 with seed 100000" in captured.out + captured.err
    fresh = Experiment(train_config(*options, "seed=100000", "experiment.total_frames=512"),
                       tmp_path / "fresh")
    fresh.train()
    expected, got = parameters(fresh), parameters(restarted)
    assert expected.keys() == got.keys()
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    best = [torch.load(tmp_path / run / "policy_best.pt", weights_only=False)
            for run in ("restarted", "fresh")]
    assert restarted.counters["best_eval_frames"] == 1024
    assert fresh.counters["best_eval_frames"] == 512
    for name, value in best[1]["actor"].items():
        assert torch.equal(value, best[0]["actor"][name]), name
    logged = (tmp_path / "restarted" / "logs" / "train" / "scalars" / "restarts.csv").read_text()
    assert float(logged.split()[0].split(",")[1]) == 1


def test_a_run_that_has_not_learned_says_so_when_its_budget_is_spent(tmp_path, capsys):
    """No evaluation of the last attempt at experiment.onset_f1: named at the end of the run,
    not when it stops early (it may still learn), nor for an attempt that reached it."""
    run(train_config(*RESTART, "experiment.stop_after_frames=768"), tmp_path / "stopped")
    assert "no periodic evaluation" not in capsys.readouterr().err
    run(train_config(*RESTART), tmp_path / "spent")
    assert ("flock-train: no periodic evaluation of attempt 1 (seed 100000, from frame 512) "
            "reached F1 >= experiment.onset_f1=1.0 (the best: 0.000): the run has not learned the "
            "task, nor has its policy_best.pt") in capsys.readouterr().err
    untrained = Experiment(train_config(), tmp_path / "untrained")
    untrained.train()
    assert untrained.no_onset_note().startswith("flock-train: no periodic evaluation reached F1")
    untrained.counters["attempt_onset"] = True
    assert untrained.no_onset_note() is None


def test_resume_after_a_restart_is_exact(tmp_path):
    straight = Experiment(train_config(*RESTART), tmp_path / "straight")
    straight.train()
    first = Experiment(train_config(*RESTART), tmp_path / "split")
    first.train(stop_after_frames=768)
    assert first.counters["restarts"] == 1
    second = Experiment(train_config(*RESTART), tmp_path / "split")
    restore(second, tmp_path / "split")
    assert second.counters["restarts"] == 1 and second.counters["frames"] == 768
    second.train()
    expected, got = parameters(straight), parameters(second)
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    # the newest checkpoint's counters read alone, as the resumed run's
    saved = read_saved_counters(tmp_path / "split")
    assert saved == second.counters and saved["frames"] > 768
    unsplit = read_saved_counters(tmp_path / "straight")
    assert saved == {**unsplit, "train_seconds": saved["train_seconds"]}  # wall time differs


def logged_evaluations(run_dir) -> list[tuple[int, float, float]]:
    """(frame, F1, F7) of each periodic evaluation, as logged."""
    scalars = Path(run_dir) / "logs/train/scalars/eval"
    columns = [dict(row.split(",") for row in (scalars / name).read_text().split())
               for name in ("F1_arrival_rate.csv", "F7_neighbour_distance.csv")]
    return [(int(frame), float(columns[0][frame]), float(columns[1][frame]))
            for frame in columns[0]]


def test_select_best_max_f7_picks_the_best_f1_of_the_tight_evaluations(tmp_path):
    """The F7 limit changes which actor is kept, not the training: with no evaluation within it
    the best of all is kept; with the tightest evaluation's F7 as the limit, that one is (named
    when its F1 is below experiment.onset_f1 and the best's is not); with a minimum F1 above that
    evaluation's, the best of all again."""
    every_128 = "experiment.eval_every_frames=128"
    algo = "algo=ddpg"  # the loop keeps actors the same way for every algorithm
    loose = Experiment(train_config(algo, every_128, "experiment.select_best_max_f7=1e-9"),
                       tmp_path / "none_tight")
    loose.train()
    evaluations = logged_evaluations(tmp_path / "none_tight")
    assert len(evaluations) == 8
    best_of_all = max(evaluations, key=lambda e: e[1])  # the first of equal F1s
    assert loose.counters["best_eval_frames"] == best_of_all[0]
    assert loose.counters["best_eval_tight"] is False
    assert loose.counters["best_f1_frames"] == best_of_all[0]
    measured = [e for e in evaluations if not math.isnan(e[2])]
    tightest = min(measured, key=lambda e: e[2])
    assert tightest[0] != best_of_all[0]  # so the limit has a choice to change
    limit = f"experiment.select_best_max_f7={tightest[2]!r}"
    tight = Experiment(train_config(algo, every_128, limit), tmp_path / "tightest")
    tight.train()
    assert logged_evaluations(tmp_path / "tightest") == evaluations
    within = [e for e in measured if e[2] <= tightest[2]]
    assert tight.counters["best_eval_frames"] == max(within, key=lambda e: e[1])[0]
    assert tight.counters["best_eval_tight"] is True
    assert tight.counters["best_eval_score"] == max(e[1] for e in within)
    assert tight.counters["best_f1_frames"] == best_of_all[0]  # policy_best_f1.pt, beside it
    kept = [torch.load(tmp_path / run / name, weights_only=False)["actor"]
            for run, name in (("none_tight", "policy_best.pt"), ("tightest", "policy_best_f1.pt"))]
    for name, value in kept[0].items():
        assert torch.equal(value, kept[1][name]), name
    # the run names a kept actor below experiment.onset_f1 when the best is not: not here (no
    # evaluation arrived), but with the best at F1 0.9 it would
    assert max(e[1] for e in evaluations) < tight.cfg.experiment.onset_f1
    assert tight._early_tight_actor_note() is None
    tight.counters.update(best_f1_score=0.9, best_f1_frames=1024)
    assert tight._early_tight_actor_note().endswith(
        f"policy_best.pt is the actor of the evaluation at {tight.counters['best_eval_frames']} "
        f"frames (F1 {tight.counters['best_eval_score']:.3f}), kept for its F7 within experiment."
        f"select_best_max_f7={tightest[2]}: no evaluation with F1 >= experiment.onset_f1=0.1 was "
        f"within it. The best F1, 0.900 at 1024 frames, is policy_best_f1.pt; "
        f"experiment.select_best_min_f1=0.1 leaves such evaluations out")
    above_within = max(e[1] for e in within) + 0.01
    assert above_within <= 1  # so a minimum F1 can leave every tight evaluation out
    learned = Experiment(train_config(algo, every_128, limit,
                                      f"experiment.select_best_min_f1={above_within!r}"),
                         tmp_path / "tight_and_learned")
    learned.train()
    assert logged_evaluations(tmp_path / "tight_and_learned") == evaluations
    assert learned.counters["best_eval_tight"] is False
    assert learned.counters["best_eval_frames"] == best_of_all[0]


def test_eval_on_task_validates_on_the_task_s_own_distances_and_trains_alike(tmp_path):
    """experiment.eval_on=task flies the periodic evaluation with the task's d1 and d3, as
    flock-eval does, not the training task's (widened by env.collision_margin): the kept actor is
    chosen on it. The training is the same either way."""
    margin = ["env.collision_margin=0.015", "experiment.eval_every_frames=128"]
    runs = {}
    for on in ("training", "task"):  # each built and trained before the next (torch's RNG)
        runs[on] = Experiment(train_config(*margin, f"experiment.eval_on={on}"), tmp_path / on)
        runs[on].train()
    task = runs["task"].cfg.env.task_config().replace(crash_on_collision=True)
    assert (task.d1, task.d3) == (TaskConfig().d1, TaskConfig().d3) == (0.02, 0.02)
    assert runs["task"].eval_task == task
    assert runs["training"].eval_task == task.replace(d1=0.035, d3=0.035)
    trained = [parameters(experiment) for experiment in runs.values()]
    for name, value in trained[0].items():
        assert torch.equal(value, trained[1][name]), name
    collisions = {on: (tmp_path / on / "logs/train/scalars/eval/F3_collision_rate.csv")
                  .read_text().split() for on in runs}
    assert len(collisions["task"]) == 8 and collisions["task"] != collisions["training"]
    # the last evaluation (at the budget's last frame) is the trained actor flown on the task
    last_frame, last_f3 = collisions["task"][-1].split(",")
    assert int(last_frame) == runs["task"].counters["frames"]
    env = with_neighbour_history(FlockingEnv(num_envs=4, task=task), 4, "frames")
    layouts = layouts_td(task, 4, runs["task"].cfg.experiment.eval_seed, torch.device("cpu"))
    flown = evaluate_metrics(fly_episodes(env, runs["task"].algorithm.policy, layouts), task)
    assert flown["F3_collision_rate"]["mean"] == pytest.approx(float(last_f3), abs=1e-6)


def test_eval_on_protocol_validates_an_equal_share_at_every_m_and_trains_alike(tmp_path):
    """experiment.eval_on=protocol flies the periodic evaluation on the task's own distances with
    an equal share of its episodes at each M of final_eval_obstacles, the unused obstacle slots
    parked: each share flies as it does alone at its M. The training is that of eval_on=task."""
    setting = ["env.collision_margin=0.015", "experiment.eval_every_frames=512",
               "experiment.eval_episodes=6", "experiment.final_eval_obstacles=[2,4,6]"]
    runs = {}
    for on in ("task", "protocol"):  # each built and trained before the next (torch's RNG)
        runs[on] = Experiment(train_config(*setting, f"experiment.eval_on={on}"), tmp_path / on)
        runs[on].train()
    trained = [parameters(experiment) for experiment in runs.values()]
    for name, value in trained[0].items():
        assert torch.equal(value, trained[1][name]), name
    protocol = runs["protocol"]
    task = protocol.cfg.env.task_config().replace(crash_on_collision=True)
    assert protocol.eval_task == task.replace(n_obstacles=6)
    assert present_obstacles(protocol.eval_layouts["obstacle_radius"]).tolist() == [2, 2, 4, 4,
                                                                                    6, 6]
    logged = (tmp_path / "protocol/logs/train/scalars/eval/F8_normalized_velocity.csv")
    last_frame, last_f8 = logged.read_text().split()[-1].split(",")
    assert int(last_frame) == protocol.counters["frames"]
    policy = protocol.algorithm.policy
    env = with_neighbour_history(FlockingEnv(num_envs=6, task=protocol.eval_task), 4, "frames")
    mixed = fly_episodes(env, policy, protocol.eval_layouts)
    f8 = evaluate_metrics(mixed, protocol.eval_task)["F8_normalized_velocity"]["mean"]
    assert f8 == pytest.approx(float(last_f8), abs=1e-6) and f8 > 0
    for share, m in enumerate((2, 4, 6)):  # each share alone, on an env of its M, unpadded
        layouts = protocol.eval_layouts[2 * share:2 * share + 2].clone()
        layouts["obstacle_pos"] = layouts["obstacle_pos"][:, :m]
        layouts["obstacle_radius"] = layouts["obstacle_radius"][:, :m]
        env = with_neighbour_history(FlockingEnv(num_envs=2, task=task.replace(n_obstacles=m)),
                                     4, "frames")
        alone = fly_episodes(env, policy, layouts)
        assert torch.allclose(alone["agents", "pos"],
                              mixed["agents", "pos"][2 * share:2 * share + 2], atol=1e-6), m
    again = mixed_layouts_td(protocol.eval_task, [2, 4, 6], 6, protocol.cfg.experiment.eval_seed)
    assert (again == protocol.eval_layouts).all()
    with pytest.raises(ValueError, match="count=5 must be a multiple of the 3 obstacle counts"):
        mixed_layouts_td(protocol.eval_task, [2, 4, 6], 5, 0)


def test_a_run_that_starts_learning_in_time_is_not_restarted(tmp_path):
    cfg = train_config(*EASY, "algo=ddpg", "experiment.eval_every_frames=4096",
                       "experiment.restart_without_onset_frames=12288", "experiment.onset_f1=0.5")
    stats = Experiment(cfg, tmp_path).train()
    assert stats["restarts"] == 0 and stats["attempt_onset"]
    evaluated = (tmp_path / "logs/train/scalars/eval/F1_arrival_rate.csv").read_text().split()
    assert any(int(step) <= 12288 and float(f1) >= 0.5
               for step, f1 in (row.split(",") for row in evaluated))


def test_restarts_stop_at_max_restarts(tmp_path):
    """Attempt 1 reaches no onset either by its own 256th frame; max_restarts=1 keeps it. The
    budget's last frame starts no attempt."""
    restarts = ["algo=ddpg",  # the loop restarts every algorithm alike
                "experiment.restart_without_onset_frames=256", "experiment.onset_f1=1.0",
                "experiment.eval_every_frames=128"]
    stats = Experiment(train_config(*restarts), tmp_path).train()
    assert stats["restarts"] == 1 and stats["attempt_start_frames"] == 256
    cfg = train_config(*restarts, "experiment.max_restarts=3")
    stats = Experiment(cfg, tmp_path / "three").train()
    assert stats["restarts"] == 3 and stats["attempt_start_frames"] == 768
    cfg = train_config(*restarts, "experiment.max_restarts=5")  # none with no frames left
    stats = Experiment(cfg, tmp_path / "five").train()
    assert stats["restarts"] == 3 and stats["frames"] == 1024


def test_sigkill_while_writing_a_checkpoint_keeps_the_previous_one(tmp_path):
    run_dir = tmp_path / "run"
    overrides = [o for o in TINY if "checkpoint_every" not in o and "total_frames" not in o]
    cmd = [sys.executable, "-m", "flock_torchrl.train", *overrides,
           "experiment.total_frames=100000", "experiment.checkpoint_every_frames=128",
           "experiment.buffer_size=60000", f"hydra.run.dir={run_dir}"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    checkpoints = run_dir / "checkpoints"
    caught = False
    deadline = time.time() + 240
    try:
        while time.time() < deadline and proc.poll() is None:
            complete = [p for p in checkpoints.glob("checkpoint-*")] if checkpoints.exists() else []
            staging = list(checkpoints.glob(".checkpoint-*.stage-*")) if complete else []
            if staging and len(complete) >= 2:
                os.kill(proc.pid, signal.SIGKILL)
                caught = True
                break
            time.sleep(0.0005)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert caught, "never saw a checkpoint being written"
    latest = find_checkpoint(run_dir)
    experiment = Experiment(train_config(), run_dir)
    restore(experiment, latest)
    assert experiment.counters["frames"] == int(latest.name.split("-")[1]) > 0


# ---------------------------------------------------------------- entry points
def test_multirun_of_two_seeds(tmp_path):
    sweep = tmp_path / "sweep"
    result = subprocess.run(
        [sys.executable, "-m", "flock_torchrl.train", "-m", "seed=0,1", *TINY,
         "experiment.total_frames=256", f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    runs = sorted(p.name for p in sweep.iterdir() if (p / "policy.pt").exists())
    assert runs == ["0_bcddpg_n6_seed0", "1_bcddpg_n6_seed1"]
    a = torch.load(sweep / runs[0] / "policy.pt", weights_only=False)["actor"]
    b = torch.load(sweep / runs[1] / "policy.pt", weights_only=False)["actor"]
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_mixed_obstacle_counts_train_and_validate_mixed_and_evaluate_each_count(tmp_path):
    cfg = train_config("env.n_obstacles=8", "+env.task.n_obstacles_min=4",
                       "experiment.total_frames=512", "experiment.eval_episodes=40",
                       "experiment.final_eval=true", "experiment.final_eval_episodes=2",
                       "experiment.final_eval_obstacles=[3]", "experiment.final_eval_compare=[]")
    experiment = Experiment(cfg, tmp_path / "probe")
    counts = present_obstacles(experiment.eval_layouts["obstacle_radius"])
    assert counts.min() >= 4 and counts.max() <= 8 and len(counts.unique()) > 2
    stats = run(cfg, tmp_path / "run")  # the protocol at M = 3 is below the training minimum
    assert stats["frames"] == 512
    report = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    assert report["config"]["n_obstacles"] == [3]
    assert "n_obstacles_min" not in report["config"]["task"]
    with pytest.raises(EvalConfigError, match="n_obstacles_min=4"):
        EvalConfig(task={"n_obstacles_min": 4}).validate()


def test_collision_margin_trains_and_validates_wider_and_evaluates_the_task(tmp_path):
    cfg = train_config("env.collision_margin=0.005", "experiment.total_frames=512",
                       "experiment.final_eval=true", "experiment.final_eval_episodes=2",
                       "experiment.final_eval_obstacles=[3]", "experiment.final_eval_compare=[]")
    # the same task as the overrides the margin study trained with (docs/training.md)
    assert cfg.env.training_task() == train_config("+env.task.d1=0.025", "+env.task.d3=0.025",
                                                   "env.collision_margin=0.0").env.training_task()
    # what the launch scripts and the twin read as the actor's task keeps the task's distances
    assert (cfg.env.task_config().d1, cfg.env.task_config().d3) == (0.02, 0.02)
    experiment = Experiment(cfg, tmp_path / "probe")
    assert (experiment.task.d1, experiment.task.d3) == (0.025, 0.025)
    assert (experiment.eval_task.d1, experiment.eval_task.d3) == (0.025, 0.025)
    run(cfg, tmp_path / "run")
    report = json.loads((tmp_path / "run" / "eval" / "metrics.json").read_text())
    task = TaskConfig().replace(**report["config"]["task"])
    assert (task.d1, task.d3) == (0.02, 0.02)


def test_checkpoint_is_a_flock_eval_policy(tmp_path):
    Experiment(train_config(), tmp_path / "run").train()
    trained = load_trained_policy(find_checkpoint(tmp_path / "run"))
    assert trained.name == "bcddpg" and trained.history_length == 4 and trained.frames == 1024
    cfg = EvalConfig(policies=[str(tmp_path / "run"), "greedy"], n_obstacles=[6], episodes=3,
                     scene_obstacles=6)
    results = evaluate(cfg, tmp_path / "eval")
    assert set(results) == {"bcddpg_seed0", "greedy"}
    assert (tmp_path / "eval" / "trajectories" / "bcddpg_seed0" / "M6").exists()


def test_init_from_starts_a_new_run_from_trained_networks(tmp_path):
    run(train_config("experiment.stop_after_frames=512"), tmp_path / "base")
    trained = Experiment(train_config(), tmp_path / "probe")
    restore(trained, tmp_path / "base")
    fine = train_config(f"init_from={tmp_path / 'base'}", "+env.task.velocity_lag=0.2",
                        "experiment.total_frames=256", "experiment.actor_lr=0.0002",
                        "experiment.critic_lr=0.0003", "algo.noise_sigma_init=0.31")
    stats = run(fine, tmp_path / "fine")
    assert stats["frames"] == 256  # counters start at zero
    # this run's learning rates and noise schedule, not those saved with the networks
    _, state = read_algorithm_state(tmp_path / "fine")
    assert [g["lr"] for g in state["actor_optimizer"]["param_groups"]] == [0.0002]
    assert [g["lr"] for g in state["critic_optimizer"]["param_groups"]] == [0.0003]
    assert state["noise"]["sigma_init"].item() == pytest.approx(0.31)
    tuned = Experiment(train_config(), tmp_path / "probe2")
    restore(tuned, tmp_path / "fine")
    before, after = parameters(trained), parameters(tuned)
    # the critic moved from the trained one, not from a fresh initialisation
    name = next(k for k in before if "value" in k and k.endswith("weight"))
    fresh = parameters(Experiment(train_config(), tmp_path / "probe3"))
    assert (after[name] - before[name]).norm() < (fresh[name] - before[name]).norm()
    with pytest.raises(TrainConfigError, match="give one of them"):
        train_config(f"init_from={tmp_path / 'base'}", f"resume={tmp_path / 'base'}")
    with pytest.raises(TrainConfigError, match="neither a checkpoint nor a run folder"):
        train_config(f"init_from={tmp_path / 'base' / 'logs'}")
    with pytest.raises(TrainConfigError, match="trained with algo.actor='bcddpg', this run has 'mlp'"):
        train_config(f"init_from={tmp_path / 'base'}", "algo=ddpg")
    with pytest.raises(TrainConfigError, match="trained with algo.network.coupler_widths="):
        train_config(f"init_from={tmp_path / 'base'}", "algo.network.coupler_widths=[32]")


def test_resume_from_the_command_line_continues_the_run(tmp_path):
    cfg = train_config("experiment.stop_after_frames=512")
    run(cfg, tmp_path / "run")
    resumed = train_config(f"resume={tmp_path / 'run'}")
    stats = run(resumed, tmp_path / "ignored")
    assert stats["frames"] == 1024
    assert find_checkpoint(tmp_path / "run").name == "checkpoint-000000001024"
    assert not Path(tmp_path / "ignored").exists()
    texts = sorted((tmp_path / "run" / "logs" / "train" / "texts").iterdir())
    assert [t.name for t in texts] == ["hparams0.txt"]  # logged when the run started, not again
    assert "resume: None" in texts[0].read_text()


def signal_long_training(args, run_dir, sig):
    """Start `flock-train` with `args` on a budget it will not finish, send `sig` once `run_dir`
    logged a loss, and return (exit code, stderr)."""
    overrides = [o for o in TINY if "total_frames" not in o and "checkpoint_every" not in o]
    proc = subprocess.Popen([sys.executable, "-m", "flock_torchrl.train", *args, *overrides,
                             "experiment.total_frames=10000000",
                             "experiment.checkpoint_every_frames=10000000"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 240
    scalars = run_dir / "logs" / "train" / "scalars" / "loss_value.csv"
    while time.time() < deadline and not scalars.exists() and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    return proc.returncode, stderr


def test_sigterm_stops_training_with_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    code, stderr = signal_long_training([f"hydra.run.dir={run_dir}"], run_dir, signal.SIGTERM)
    assert code == 128 + signal.SIGTERM, stderr[-2000:]  # unfinished, as a kill
    latest = find_checkpoint(run_dir)
    frames = int(latest.name.split("-")[1])
    assert 0 < frames < 10_000_000
    assert f"stopped by SIGTERM at {frames} frames" in stderr
    assert f"flock-train resume={run_dir}" in stderr
    assert not (run_dir / "eval").exists()  # an interrupted run is not evaluated
    # a resume continues the saved config: a setting it would ignore is an error, before any work
    refused = subprocess.run([sys.executable, "-m", "flock_torchrl.train", f"resume={run_dir}",
                              "experiment.total_frames=2048", "threads=1",
                              f"hydra.run.dir={tmp_path / 'refused'}"],  # not the repo's outputs/
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2  # one line that names the setting, no traceback
    assert "train.py: error: resume=" in refused.stderr and "Traceback" not in refused.stderr
    assert "['experiment.total_frames=2048'] would be ignored" in refused.stderr
    assert find_checkpoint(run_dir) == latest
    # a resume keeps its Hydra record inside the run, not in a new folder beside it
    resumed = subprocess.run([sys.executable, "-m", "flock_torchrl.train", f"resume={run_dir}",
                              f"experiment.stop_after_frames={frames + 128}", "threads=1"],
                             capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert find_checkpoint(run_dir).name == f"checkpoint-{frames + 128:012d}"
    assert not (tmp_path / "outputs").exists()
    (record,) = (run_dir / "resumes").iterdir()
    assert f"resume={run_dir}" in (record / ".hydra" / "overrides.yaml").read_text()
    # settings of the run not on the resume's command line stay as saved, not as composed
    experiment = read_saved_config(find_checkpoint(run_dir))["experiment"]
    assert experiment["final_eval"] is False and experiment["max_wall_minutes"] is None
    assert "final_eval: true" in (record / ".hydra" / "config.yaml").read_text()


def test_a_resume_keeps_the_run_s_settings_unless_its_command_line_gives_them(tmp_path):
    run(train_config("experiment.stop_after_frames=512", "experiment.max_wall_minutes=30",
                     "experiment.stop_without_arrival_frames=5000", "threads=1"), tmp_path)
    saved = read_saved_config(find_checkpoint(tmp_path))
    requested = train_config(f"resume={tmp_path}", "experiment.final_eval=true",
                             "experiment.select_best=false", "threads=2")
    kept = resumed_config(saved, requested)
    assert (kept.experiment.final_eval, kept.experiment.max_wall_minutes,
            kept.experiment.select_best) == (False, 30, True)
    # the invocation's own settings are this command's
    assert (kept.experiment.stop_after_frames, kept.experiment.stop_without_arrival_frames,
            kept.threads) == (None, None, 2)
    changed = resumed_config(saved, requested, {"experiment.final_eval",
                                                "experiment.max_wall_minutes"})
    assert (changed.experiment.final_eval, changed.experiment.max_wall_minutes,
            changed.experiment.select_best) == (True, None, True)


def test_sigint_stops_a_sweep_instead_of_going_on_to_its_next_job(tmp_path):
    sweep = tmp_path / "sweep"
    code, stderr = signal_long_training(["-m", "seed=0,1", f"hydra.sweep.dir={sweep}"],
                                        sweep / "0_bcddpg_n6_seed0", signal.SIGINT)
    assert code == 128 + signal.SIGINT, stderr[-2000:]
    assert find_checkpoint(sweep / "0_bcddpg_n6_seed0").exists()
    assert not (sweep / "1_bcddpg_n6_seed1").exists()


def test_periodic_evaluation_keeps_the_best_policy(tmp_path):
    experiment = Experiment(train_config(), tmp_path)
    experiment.train()
    assert (tmp_path / "policy_best.pt").exists()
    assert experiment.counters["best_eval_frames"] in (512, 1024)
    best = torch.load(tmp_path / "policy_best.pt", weights_only=False)
    assert best["frames"] == experiment.counters["best_eval_frames"]


RESULTS = Path(__file__).resolve().parent.parent / "results"


@pytest.mark.parametrize("name", ["train_seed0/bcddpg_seed0_best.pt",
                                  "train_seed0/ddpg_seed0_best.pt",
                                  *[f"train_r200/{a}_seed{s}_best.pt" for a in ("bcddpg", "ddpg")
                                    for s in (0, 1, 2)],
                                  *[f"recipes/free2_m8_seed{s}_best.pt" for s in (0, 1, 2)],
                                  *[f"recipes/{a}_avg_m8_seed{s}_best.pt"
                                    for a in ("bcddpg", "ddpg") for s in (0, 1, 2, 3, 4, 5)],
                                  *[f"recipes/bcddpg_c256_m8_seed{s}_best.pt"
                                    for s in (0, 1, 2, 3, 4, 5, 6)],
                                  "recipes/bcddpg_c256lin_m8_seed0_best.pt",
                                  *[f"recipes/bcddpg_lin_m8_seed{s}_best.pt"
                                    for s in (0, 1, 2, 3, 4)],
                                  *[f"recipes/bcddpg_perobs_m6_seed{s}_best.pt" for s in (0, 1)],
                                  *[f"recipes/{a}_avg_m6_seed{s}_best.pt"
                                    for a in ("bcddpg", "ddpg") for s in (0, 1, 2)],
                                  *[f"recipes/ddpg_avg_m6_seed{s}_best.pt" for s in (3, 4, 5)],
                                  *[f"recipes/bcddpg_c256{v}_m6_seed{s}_best.pt"
                                    for v in ("", "trk", "pp") for s in (0, 1, 2)],
                                  *[f"recipes/bcddpg_c256pp_m6_seed{s}_best.pt" for s in (3, 4, 5)],
                                  *[f"recipes/bcddpg_c256trkpp_m6_seed{s}_best.pt"
                                    for s in (0, 1, 2, 3)],
                                  *[f"recipes/{a}_m6_seed{s}_best.pt" for a in
                                    ("bcddpg_c256pp", "ddpg_avg") for s in (6, 7, 8, 9)],
                                  *[f"recipes/{a}_sig03_m6_seed{s}_best.pt" for a in
                                    ("bcddpg_c256pp", "ddpg") for s in (0, 1, 2, 3, 4, 5)],
                                  "recipes/ddpg_avg_m6_seed5_last.pt",
                                  "recipes/bcddpg_c256trk_m6_seed1_last.pt",
                                  # fine-tunes whose init_from run is not in the repository
                                  "twin/bcddpg_twin_seed2_best.pt",
                                  "twin/bcddpg_twin_delay2_seed2_best.pt",
                                  *[f"twin/rates/bcddpg_{v}_seed2_best.pt"
                                    for v in ("src552k", "twin_intended", "twin_source_rates")]])
def test_committed_policies_still_load_and_fly(name):
    path = RESULTS / name
    trained = load_trained_policy(path)
    assert trained.neighbour_history == ("tracks" if "trk" in name else "frames")
    # 10 steps: past the neighbour window's 4 (flying a full episode took 7-10x as long)
    task = trained.config.env.task_config().replace(crash_on_collision=True, max_steps=10)
    layouts = layouts_td(task, 2, 2_000_000)
    env = with_neighbour_history(FlockingEnv(num_envs=2, task=task), trained.history_length,
                                 trained.neighbour_history)
    traj = fly_episodes(env, trained.module, layouts)
    assert traj.batch_size == (2, 11)
    pos = traj["agents", "pos"]
    assert torch.isfinite(pos).all() and (pos[:, -1] != pos[:, 0]).any(-1).all()  # all moved


def test_crash_curriculum_switches_crashes_on_at_the_given_frame(tmp_path):
    experiment = Experiment(train_config("env.crash_on_after_frames=512"), tmp_path)
    assert not experiment.env.base_env.task.crash_on_collision
    experiment.train(stop_after_frames=512)
    assert not experiment.env.base_env.task.crash_on_collision  # switches before the next batch
    resumed = Experiment(train_config("env.crash_on_after_frames=512"), tmp_path)
    restore(resumed, tmp_path)
    resumed.train(stop_after_frames=640)
    assert resumed.env.base_env.task.crash_on_collision


def test_training_with_two_collector_processes_runs_and_resumes(tmp_path):
    """experiment.collector_workers=2: MultiSyncCollector, each worker with env.num_envs episodes;
    a resume continues (the workers' episodes restart: exact resume needs one process)."""
    cfg = train_config("experiment.collector_workers=2", "experiment.frames_per_batch=256")
    experiment = Experiment(cfg, tmp_path)
    stats = experiment.train(stop_after_frames=512)
    assert stats["frames"] == 512 and stats["updates"] > 0
    assert experiment.running_return.shape == (16,)  # 2 workers x 8 episodes
    resumed = Experiment(cfg, tmp_path)
    restore(resumed, tmp_path)
    assert resumed.train()["frames"] == 1024
    assert load_trained_policy(tmp_path).frames == 1024


def test_a_restart_with_two_collector_processes_replaces_them(tmp_path):
    cfg = train_config("experiment.collector_workers=2", "experiment.frames_per_batch=256",
                       *RESTART)
    experiment = Experiment(cfg, tmp_path)
    stats = experiment.train()
    assert stats["restarts"] == 1 and stats["frames"] == 1024 and stats["updates"] > 0
    assert load_trained_policy(tmp_path).frames == 1024


@pytest.mark.parametrize("folder, policy, label, m", [
    ("train_r200/eval", "train_r200/bcddpg_seed0_best.pt", "bcddpg_seed0", 6),
    ("recipes/eval_free2_m8", "recipes/free2_m8_seed1_best.pt", "bcddpg_seed1", 10),
    ("recipes/eval_avg_m8", "recipes/bcddpg_avg_m8_seed2_best.pt", "bcddpg_seed2", 6),
])
def test_flock_eval_reproduces_the_committed_bcddpg_figure(folder, policy, label, m, tmp_path):
    """A protocol row of a committed report from the committed actor alone. On the CPU that
    wrote it the row is equal to 1e-6; another CPU's float kernels moved one UAV's outcome (of
    3,000) and F7 by 2e-5 (measured on an AMD EPYC), so the bounds allow two outcomes."""
    committed = json.loads((RESULTS / folder / "metrics.json").read_text())
    expected = committed["metrics"][label][str(m)]
    cfg = EvalConfig(policies=[str(RESULTS / policy)], n_obstacles=[m],
                     episodes=committed["config"]["episodes"], scene_obstacles=m)
    got = evaluate(cfg, tmp_path)[label][str(m)]
    one_uav = 1 / (cfg.episodes * cfg.n_agents)
    for metric in ("F1_arrival_rate", "F3_collision_rate", "F4_stray_rate"):
        assert got[metric]["mean"] == pytest.approx(expected[metric]["mean"],
                                                    abs=2 * one_uav + 1e-9), metric
    for metric in ("F7_neighbour_distance", "F8_normalized_velocity"):
        assert got[metric]["mean"] == pytest.approx(expected[metric]["mean"], rel=1e-3), metric
