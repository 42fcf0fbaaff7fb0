"""Every algorithm plug-in through the one training loop, and a user's algorithm by config alone."""

from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from test_training import EASY, TINY, assert_learns_the_easy_task, train_config
from torchrl.modules import AdditiveGaussianModule

from flock_torchrl import CONF_DIR
from flock_torchrl.algorithms import Algorithm, flatten_active_agents
from flock_torchrl.checkpoint import load_trained_policy, read_algorithm_state, restore
from flock_torchrl.config import TrainConfigError, train_config_from_hydra
from flock_torchrl.experiment import Experiment
from flock_torchrl.models import NetworkConfig, make_critic, make_mlp_actor
from flock_torchrl.models.central import CentralQ
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.rollout import fly_episodes, layouts_td
from flock_torchrl.train import run

ALGOS = [("td3", []), ("td3", ["algo.actor=mlp"]), ("maddpg", []), ("maddpg", ["algo.actor=mlp"]),
         ("ippo", []), ("ippo", ["algo.actor=mlp"]), ("mappo", [])]
# on-policy: every collected batch is the buffer (PPO epochs x minibatches over it)
PPO_EASY = ["experiment.updates_per_batch=8", "experiment.batch_size=128",
            "experiment.warmup_frames=0", "experiment.buffer_size=512"]


def easy(algo):
    """The easy task's overrides for `algo` (its own noise setting only where it has one)."""
    if algo in ("ippo", "mappo"):
        return [o for o in EASY if not o.startswith("algo.")] + PPO_EASY
    return EASY


@pytest.mark.parametrize("algo, extra", ALGOS)
def test_tiny_training_of_each_algorithm_writes_a_policy_that_flies(algo, extra, tmp_path):
    stats = Experiment(train_config(f"algo={algo}", *extra), tmp_path).train()
    assert stats["frames"] == 1024 and stats["updates"] > 0
    assert all(torch.isfinite(torch.tensor(stats[k])) for k in ("loss_value", "loss_actor"))
    policy = load_trained_policy(tmp_path)
    assert policy.name == algo
    task = policy.config.env.task_config().replace(crash_on_collision=True, max_steps=10)
    env = with_neighbour_history(FlockingEnv(num_envs=4, task=task), policy.history_length)
    traj = fly_episodes(env, policy.module, layouts_td(task, 4, 2_000_000))
    assert traj.batch_size == (4, 11)
    assert torch.isfinite(traj["agents", "pos"]).all()


@pytest.mark.parametrize("algo", ["bcddpg", "ddpg", "td3", "maddpg", "ippo", "mappo"])
@pytest.mark.parametrize("env", ["vmas_navigation", "pettingzoo_flocking"])
def test_each_algorithm_trains_on_another_env(algo, env, tmp_path):
    """The loop and the algorithms unchanged on VMAS and through torchrl's PettingZooWrapper."""
    stats = Experiment(train_config(f"env={env}", f"algo={algo}", "algo.actor=mlp",
                                    "env.num_envs=4", "experiment.frames_per_batch=64",
                                    "experiment.total_frames=256", "experiment.warmup_frames=128",
                                    "experiment.eval_every_frames=256"), tmp_path).train()
    assert stats["frames"] == 256 and stats["updates"] > 0
    assert torch.isfinite(torch.tensor(stats["loss_value"]))
    score = "eval/episode_return" if env.startswith("vmas") else "eval/F1_arrival_rate"
    assert score in stats
    assert load_trained_policy(tmp_path).config.env.kind == env.split("_")[0]


def test_the_bcddpg_actor_needs_the_flocking_task():
    with pytest.raises(TrainConfigError, match="algo.actor=bcddpg"):
        train_config("env=vmas_navigation", "algo=bcddpg")


@pytest.mark.parametrize("algo", ["td3", "maddpg", "ippo", "mappo"])
def test_each_algorithm_learns_the_easy_task(algo, tmp_path):
    assert_learns_the_easy_task(Experiment(train_config(*easy(algo), f"algo={algo}"), tmp_path))


@pytest.mark.parametrize("algo", ["td3", "maddpg", "ippo"])
def test_resume_is_exact_for_each_algorithm(algo, tmp_path):
    straight = Experiment(train_config(f"algo={algo}"), tmp_path / "straight")
    straight.train()
    Experiment(train_config(f"algo={algo}"), tmp_path / "split").train(stop_after_frames=512)
    second = Experiment(train_config(f"algo={algo}"), tmp_path / "split")
    restore(second, tmp_path / "split")
    second.train()
    expected = straight.algorithm.loss.state_dict()
    got = second.algorithm.loss.state_dict()
    assert expected.keys() == got.keys()
    for name in expected:
        assert torch.equal(expected[name], got[name]), name


def test_td3_updates_the_actor_every_policy_delay_critic_updates(tmp_path):
    experiment = Experiment(train_config("algo=td3", "algo.policy_delay=3"), tmp_path)
    experiment.train(stop_after_frames=128)  # before warm-up ends: stored, not yet updated
    algorithm = experiment.algorithm
    assert algorithm.critic_updates == 0
    actor = lambda: [p.clone() for p in algorithm.policy.parameters()]
    critic = lambda: [p.clone() for p in algorithm.loss.qvalue_network_params.values(True, True)]
    changed = lambda a, b: any(not torch.equal(x, y) for x, y in zip(a, b))
    for step in (1, 2, 3):
        before_actor, before_critic = actor(), critic()
        algorithm.update(experiment.buffer.sample())
        assert changed(before_critic, critic())
        assert changed(before_actor, actor()) == (step == 3), step


def _saturated_neighbour_proposal(experiment, bias: float = 8.0):
    """Push the neighbour sub-actor's pre-tanh proposal to `bias`; its last Linear layer."""
    [module] = [m for m in experiment.algorithm._actor.modules()
                if getattr(m, "out_keys", None) == [("agents", "a_neighbours")]]
    last = [m for m in module.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(bias)
    return last


@pytest.mark.parametrize("weight", [0.0, 0.01])
def test_proposal_penalty_pulls_a_saturated_sub_actor_off_the_tail(weight, tmp_path):
    experiment = Experiment(train_config("algo.action_penalty_free=2.0",
                                         f"algo.proposal_penalty={weight}"), tmp_path)
    experiment.train(stop_after_frames=128)  # before warm-up ends: stored, not yet updated
    last = _saturated_neighbour_proposal(experiment)
    stats = [experiment.algorithm.update(experiment.buffer.sample()) for _ in range(20)]
    if weight == 0:
        assert all("proposal_preactivation_sq" not in s for s in stats)
        return
    # the three sub-actors' proposals: the neighbour's at 8 dominates the mean square
    assert float(stats[0]["proposal_preactivation_sq"]) > 64 / 3
    assert (8.0 - last.bias).min() > 0.9 * 20 * 1e-3  # Adam: about lr per update, downwards
    assert float(stats[-1]["proposal_preactivation_sq"]) < float(
        stats[0]["proposal_preactivation_sq"])


def test_proposal_penalty_needs_squashed_sub_actors():
    for overrides in (["algo=ddpg"], ["algo.network.sub_actor_squash=false"]):
        with pytest.raises(TrainConfigError, match="proposal_penalty=0.01 needs squashed"):
            train_config("algo.proposal_penalty=0.01", *overrides)


def _bcddpg_parts(actor):
    """The modules of a BCDDPG actor by the key each writes last (`a_target`, `a_neighbours`,
    `a_obstacles`, `neighbour_encoding`: the sub-actors and the neighbours' LSTM), and the
    coupler."""
    parts = {key[-1]: m for m in actor.modules() for key in getattr(m, "out_keys", [])
             if key[-1].startswith("a_") or key[-1] == "neighbour_encoding"}
    coupler = [m for m in actor.modules()
               if getattr(m, "out_keys", None) == [("agents", "action_preactivation")]][0]
    return parts, coupler


def test_behaviour_critic_drives_each_sub_actor_by_its_own_head_only(tmp_path):
    experiment = Experiment(train_config("algo.behaviour_critic_weight=1.0"), tmp_path)
    experiment.train(stop_after_frames=128)  # before warm-up ends: stored, not yet updated
    algorithm, sample = experiment.algorithm, experiment.buffer.sample()
    assert sample["next", "agents", "behaviour_reward"].shape == (64, 3)
    behaviour, actor = algorithm._behaviour, algorithm._actor
    actor_out = actor(sample.select(*actor.in_keys, strict=False))
    _, proposal_loss = behaviour.losses(sample, algorithm._next_target_action(sample), actor_out)
    modules, coupler = _bcddpg_parts(actor)
    target_params = list(modules["a_target"].parameters())
    got = torch.autograd.grad(proposal_loss, target_params, retain_graph=True)
    # the target sub-actor's gradient is that of its own head alone, -Q_b[0](s, a_f) / 3
    state = sample.select(*behaviour._state_keys).set(("agents", "action"),
                                                      actor_out["agents", "a_target"])
    own = -behaviour.critic(state)["agents", "state_action_value"][:, 0].mean() / 3
    expected = torch.autograd.grad(own, target_params)
    for g, e in zip(got, expected):
        assert torch.allclose(g, e, atol=1e-6)
    assert any(g.abs().sum() > 0 for g in got)
    # neither the critic's weights nor the coupler are moved by the proposals' loss
    untouched = list(behaviour.critic.parameters()) + list(coupler.parameters())
    grads = torch.autograd.grad(proposal_loss, untouched, allow_unused=True)
    assert all(g is None or not g.any() for g in grads)


@pytest.mark.parametrize("detached", [False, True])
def test_detached_proposals_leave_the_sub_actors_to_their_behaviour_heads(tmp_path, detached):
    experiment = Experiment(train_config("algo.behaviour_critic_weight=1.0",
                                         f"algo.proposals_detached={str(detached).lower()}"),
                            tmp_path)
    experiment.train(stop_after_frames=128)
    algorithm, sample = experiment.algorithm, experiment.buffer.sample()
    actor = algorithm._actor
    modules, coupler_module = _bcddpg_parts(actor)
    assert len(modules) == 4  # three proposals and the neighbours' LSTM
    sub_actors = [p for m in modules.values() for p in m.parameters()]
    coupler = list(coupler_module.parameters())
    actor_loss = algorithm.loss(sample)["loss_actor"]
    to_sub = torch.autograd.grad(actor_loss, sub_actors, retain_graph=True, allow_unused=True)
    to_coupler = torch.autograd.grad(actor_loss, coupler, allow_unused=True)
    assert any(g is not None and g.any() for g in to_coupler)
    assert all(g is None or not g.any() for g in to_sub) == detached
    # the proposals' own loss (their behaviour heads, the proposal penalty) still reaches them
    extra, _ = algorithm._actor_extras(sample)
    from_heads = torch.autograd.grad(extra, sub_actors, allow_unused=True)
    assert any(g is not None and g.any() for g in from_heads)


def test_detached_proposals_need_the_behaviour_critic():
    with pytest.raises(TrainConfigError, match="proposals_detached=true leaves the sub-actors "
                                               "nothing to learn from .* is 0.0"):
        train_config("algo.proposals_detached=true")


def test_behaviour_critic_bootstraps_only_transitions_that_did_not_terminate(tmp_path):
    experiment = Experiment(train_config("algo.behaviour_critic_weight=1.0"), tmp_path)
    experiment.train(stop_after_frames=128)
    algorithm = experiment.algorithm
    sample = experiment.buffer.sample()
    sample["next", "agents", "terminated"][::2] = True
    sample["next", "agents", "terminated"][1::2] = False
    behaviour, actor = algorithm._behaviour, algorithm._actor
    next_action = algorithm._next_target_action(sample)
    actor_out = actor(sample.select(*actor.in_keys, strict=False))
    value_loss, _ = behaviour.losses(sample, next_action, actor_out)
    reward = sample["next", "agents", "behaviour_reward"]
    nxt = sample["next"].select(*behaviour._state_keys).set(("agents", "action"), next_action)
    q_next = behaviour.target(nxt)["agents", "state_action_value"].detach()
    target = reward + 0.9 * q_next * torch.tensor([0.0, 1.0]).repeat(32).unsqueeze(-1)
    pred = behaviour.critic(sample.select(*behaviour._state_keys, ("agents", "action")))
    assert value_loss.item() == pytest.approx(
        torch.nn.functional.mse_loss(pred["agents", "state_action_value"], target).item(),
        rel=1e-5)


def test_init_from_across_runs_with_and_without_a_behaviour_critic(tmp_path):
    with_critic = ["algo.behaviour_critic_weight=1.0"]
    short = ["experiment.total_frames=384", "experiment.critic_lr=0.0003"]
    run(train_config("experiment.stop_after_frames=512", *with_critic), tmp_path / "with")
    assert run(train_config(f"init_from={tmp_path / 'with'}", *short),
               tmp_path / "without")["frames"] == 384  # the behaviour critic is left out
    assert "behaviour_critic" not in read_algorithm_state(tmp_path / "without")[1]
    run(train_config(f"init_from={tmp_path / 'without'}", *with_critic, *short),
        tmp_path / "new")  # a new behaviour critic beside the trained networks
    run(train_config(f"init_from={tmp_path / 'with'}", *with_critic, *short), tmp_path / "again")
    _, state = read_algorithm_state(tmp_path / "again")
    # the trained behaviour critic, with this run's learning rate
    assert [g["lr"] for g in state["behaviour_critic"]["optimizer"]["param_groups"]] == [0.0003]


NEEDS_PROPOSALS = r"behaviour_critic_weight=1(\.0)? needs squashed sub-actor proposals"


@pytest.mark.parametrize("overrides, message", [
    (["algo.behaviour_critic_weight=-1"], "behaviour_critic_weight=-1 must be >= 0"),
    (["algo=ddpg", "algo.behaviour_critic_weight=1"], NEEDS_PROPOSALS),
    (["algo.network.sub_actor_squash=false", "algo.proposal_penalty=0",
      "algo.behaviour_critic_weight=1"], NEEDS_PROPOSALS),
])
def test_behaviour_critic_settings_are_checked(overrides, message):
    with pytest.raises(TrainConfigError, match=message):
        train_config(*overrides)


# ---------------------------------------------------------------- the centralized critic
def test_central_critic_reads_the_other_uavs_but_not_those_no_longer_flying():
    torch.manual_seed(0)
    n, obs, act = 4, 7, 2
    q = CentralQ(n, obs, act, [32], "relu", torch.ones(obs), torch.ones(obs))
    own, world = torch.randn(3, n, obs), torch.randn(3, n, obs)
    action, status = torch.rand(3, n, act) * 2 - 1, torch.zeros(3, n, dtype=torch.long)
    base = q(own, world, action, status)
    assert base.shape == (3, n, 1)
    moved = action.clone()
    moved[:, 2] = -moved[:, 2]
    changed = (q(own, world, moved, status) - base).abs().squeeze(-1) > 1e-6
    assert changed[:, [0, 1, 3]].all()  # every other UAV's value depends on UAV 2's action
    status[:, 2] = 1  # UAV 2 arrived: what it observes and does no longer counts
    world_moved = world.clone()
    world_moved[:, 2] = 9.0
    others = [0, 1, 3]
    assert torch.allclose(q(own, world_moved, moved, status)[:, others],
                          q(own, world, action, status)[:, others])


def test_maddpg_losses_ignore_uavs_that_are_no_longer_flying(tmp_path):
    experiment = Experiment(train_config("algo=maddpg"), tmp_path)
    experiment.train(stop_after_frames=256)
    sample = experiment.buffer.sample().clone()
    assert sample.get("agents").batch_size == torch.Size([64, 6])  # steps, UAVs
    active = sample.get(("agents", "active"))
    active[:, 0] = False
    loss = experiment.algorithm.loss
    reference = loss(sample.clone())
    poisoned = sample.clone()
    poisoned.get(("next", "agents", "reward"))[:, 0] = 1e6
    got = loss(poisoned)
    assert torch.allclose(reference["loss_value"], got["loss_value"])
    assert torch.isfinite(got["loss_value"])


# ---------------------------------------------------------------- a user's own algorithm
@dataclass
class OneStepConfig:
    noise_sigma: float = 0.3
    widths: tuple = (64, 64)

    def validate(self):
        if self.noise_sigma < 0:
            raise ValueError(f"algo.noise_sigma={self.noise_sigma} must be >= 0")


class OneStepLoss(torch.nn.Module):
    """A critic of the immediate reward and an actor that climbs it (DPG with gamma = 0)."""

    def __init__(self, actor, critic):
        super().__init__()
        self.actor, self.critic = actor, critic

    def forward(self, sample):
        q_taken = self.critic(sample.clone()).get(("agents", "state_action_value"))
        loss_value = (q_taken - sample.get(("next", "agents", "reward"))).pow(2).mean()
        proposed = self.critic(self.actor(sample.select("agents").clone()))
        loss_actor = -proposed.get(("agents", "state_action_value")).mean()
        return loss_actor, loss_value


class OneStepAlgorithm(Algorithm):
    """Defined outside the package; `algo._target_` names it (see `user_algo_dir`)."""

    config_class = OneStepConfig

    def __init__(self, config, env_info, hparams, device):
        super().__init__(config, env_info, hparams, device)
        net = NetworkConfig(actor_widths=list(config.widths), critic_widths=list(config.widths),
                            egocentric=True)
        self.actor = make_mlp_actor(env_info.observation_sizes, net, env_info.task)
        critic = make_critic(env_info.observation_sizes, net, env_info.task)
        self.loss = OneStepLoss(self.actor, critic)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=hparams.actor_lr)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=hparams.critic_lr)
        noise = AdditiveGaussianModule(spec=env_info.action_spec[("agents", "action")],
                                       sigma_init=config.noise_sigma, sigma_end=config.noise_sigma,
                                       action_key=("agents", "action"))
        self.explore = TensorDictSequential(self.actor, noise)

    @property
    def policy(self):
        return self.actor

    @property
    def exploration_policy(self):
        return self.explore

    def process_batch(self, batch):
        keys = ["obs_target", "obs_neighbours", "obs_obstacles", "observation"]
        flat = flatten_active_agents(batch, keys + ["action"], ["reward"])
        flat.set(("next", "agents", "reward"), flat.get(("next", "agents", "reward")) * 0.1)
        return flat

    def update(self, sample):
        loss_actor, loss_value = self.loss(sample)
        self.actor_opt.zero_grad()
        loss_actor.backward()
        self.actor_opt.step()
        self.critic_opt.zero_grad()
        loss_value.backward()
        self.critic_opt.step()
        return {"loss_actor": loss_actor.detach(), "loss_value": loss_value.detach()}

    def state_dict(self):
        return {"loss": self.loss.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict()}

    def load_state_dict(self, state):
        self.loss.load_state_dict(state["loss"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])


@pytest.fixture
def user_algo_dir(tmp_path) -> Path:
    """A user's config folder: `algo/one_step.yaml` pointing at the class in this file."""
    folder = tmp_path / "my_conf"
    (folder / "algo").mkdir(parents=True)
    (folder / "algo" / "one_step.yaml").write_text(
        f"_target_: {__name__}.OneStepAlgorithm\nname: one_step\nnoise_sigma: 0.3\n"
        f"widths: [64, 64]\n")
    return folder


def compose_user(folder: Path, *overrides):
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return train_config_from_hydra(compose("config", overrides=[
            f"hydra.searchpath=[file://{folder}]", "algo=one_step", *overrides]))


def test_a_user_algorithm_plugged_by_config_alone_learns(user_algo_dir, tmp_path):
    cfg = compose_user(user_algo_dir, *[o for o in EASY if not o.startswith("algo.")])
    assert cfg.algorithm_class() is OneStepAlgorithm
    assert_learns_the_easy_task(Experiment(cfg, tmp_path / "run"))
    assert load_trained_policy(tmp_path / "run").name == "one_step"


def test_a_user_algorithm_setting_is_checked_by_its_own_config(user_algo_dir):
    with pytest.raises(TrainConfigError, match="noise_sigma"):
        compose_user(user_algo_dir, *TINY, "algo.noise_sigma=-1")
