import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.modules import LSTMModule

from flock_torchrl import dynamics as dyn
from flock_torchrl.dynamics import OBSTACLE_SLOT_SIZE, observation_sizes
from flock_torchrl.envs import FlockingEnv, with_neighbour_history
from flock_torchrl.envs.history import NeighbourWindow
from flock_torchrl.models import NetworkConfig, make_bcddpg_actor, make_critic, make_mlp_actor
from flock_torchrl.models.mlp import recorded_proposals
from flock_torchrl.models.egocentric import EgocentricObservation, rotate_into_heading
from flock_torchrl.models.scaling import observation_scales
from flock_torchrl.task import TaskConfig

HISTORY = ("agents", "neighbour_history")


def rollout(steps=8, seed=0):
    """Random actions, seeded; no crashes, so no episode restarts within the window."""
    torch.manual_seed(seed)
    env = with_neighbour_history(FlockingEnv(num_envs=2, seed=seed, crash_on_collision=False), 4)
    return env.rollout(steps, break_when_any_done=False)


@pytest.fixture
def actor():
    torch.manual_seed(0)
    return make_bcddpg_actor(observation_sizes(TaskConfig()), NetworkConfig(), TaskConfig())


def test_history_window_holds_exactly_the_last_four_neighbour_observations():
    td = rollout()
    window, obs = td[HISTORY], td["agents", "obs_neighbours"]
    for t in range(3, 8):
        assert torch.equal(window[:, t], obs[:, t - 3:t + 1].transpose(1, 2))


def test_history_is_zero_before_the_first_step():
    td = rollout()
    assert torch.equal(td[HISTORY][:, 0, :, :3], torch.zeros(2, 6, 3, 25))


def test_tracks_follow_each_present_neighbour_back_through_the_window():
    torch.manual_seed(0)  # random actions; no crashes, so no episode restarts in the window
    env = with_neighbour_history(FlockingEnv(num_envs=2, seed=0, crash_on_collision=False), 4,
                                 "tracks")
    td = env.rollout(8, break_when_any_done=False)
    window, pos, vel = td[HISTORY], td["agents", "pos"], td["agents", "vel"]
    assert torch.equal(window[..., -1, :], td["agents", "obs_neighbours"])
    flying = td["agents", "status"] == dyn.FLYING
    for t in range(3, 8):
        now = dyn.first_neighbours(
            dyn.select_neighbours(env.task, dyn.pairwise_distance(pos[:, t]), flying[:, t]), 5)
        for w in range(4):
            step = t - 3 + w
            expected = dyn.neighbour_block(pos[:, step], vel[:, step], now)
            assert torch.allclose(window[:, t, :, w], expected, atol=1e-6), (t, w)
    # the window changes what the actor sees, not how the episodes run
    frames = with_neighbour_history(FlockingEnv(num_envs=2, seed=0, crash_on_collision=False),
                                    4).rollout(
        8, policy=_replay(td["agents", "action"]), break_when_any_done=False)
    assert torch.equal(frames["agents", "obs_neighbours"], td["agents", "obs_neighbours"])


def _replay(actions):
    step = iter(range(actions.shape[1]))

    def policy(td):
        td.set(("agents", "action"), actions[:, next(step)])
        return td
    return policy


def test_tracks_start_empty_and_a_partial_reset_clears_only_its_episode():
    actions = torch.rand(6, 2, 6, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    windows = []
    for partial_reset in (False, True):
        env = with_neighbour_history(FlockingEnv(num_envs=2, seed=0), 4, "tracks")
        td = env.reset()
        assert torch.equal(td[HISTORY][..., :3, :], torch.zeros(2, 6, 3, 25))
        for t in range(6):
            td = env.step(td.set(("agents", "action"), actions[t]))["next"]
            if partial_reset and t == 3:  # as a collector does: the reset values where flagged
                flags = torch.tensor([[True], [False]])
                started = env.reset(TensorDict({"_reset": flags}, [2]))
                td = torch.where(flags, started, td.select(*started.keys(True, True)))
        windows.append(td[HISTORY])
    straight, restarted = windows
    assert torch.equal(restarted[1], straight[1])
    assert torch.equal(restarted[0, :, :1], torch.zeros(6, 1, 25))
    assert restarted[0, :, 1:].abs().sum(-1).gt(0).all()
    assert straight[0].abs().sum(-1).gt(0).all()


@pytest.mark.parametrize("kind", ["frames", "tracks"])
def test_window_built_outside_the_env_equals_the_envs(kind):
    torch.manual_seed(0)
    env = with_neighbour_history(FlockingEnv(num_envs=2, seed=3, crash_on_collision=False), 4,
                                 kind)
    td = env.rollout(7, break_when_any_done=False)
    built = NeighbourWindow(kind, 4, env.task, num_envs=2)
    for t in range(7):
        plain = td[:, t].exclude(HISTORY)
        assert torch.equal(built.append(plain)[HISTORY], td[:, t][HISTORY]), t
    assert built.steps == 7
    built.clear()
    assert built.window is None
    first = built.append(td[:, 5].exclude(HISTORY))[HISTORY]
    assert torch.equal(first[..., :3, :], torch.zeros(2, 6, 3, 25))


def test_unknown_history_kind_is_named():
    with pytest.raises(ValueError, match="neighbour_history='stack'"):
        with_neighbour_history(FlockingEnv(num_envs=1), 4, "stack")


def test_action_depends_on_each_of_the_last_four_steps(actor):
    step = rollout()[:, 6]
    base = actor(step.clone())["agents", "action"]
    for slot in range(4):
        changed = step.clone()
        changed[HISTORY][..., slot, :] += 0.05
        assert not torch.allclose(actor(changed)["agents", "action"], base), slot


def test_recorded_proposals_are_the_sub_actors_pre_tanh_proposals(actor):
    step = rollout()[:, 6]
    with recorded_proposals(actor) as proposals:
        out = actor(step.clone())
        recorded = proposals()
    assert len(recorded) == 3
    for pre, key in zip(recorded, ["a_target", "a_neighbours", "a_obstacles"]):
        assert torch.allclose(torch.tanh(pre), out["agents", key])
    assert proposals() == []  # nothing kept after the block


def test_action_carries_no_state_from_earlier_calls(actor):
    td = rollout()
    first = actor(td[:, 6].clone())["agents", "action"]
    for t in range(6):  # earlier steps through the same actor
        actor(td[:, t].clone())
    other = rollout(seed=5)[:, 3]
    actor(other.clone())
    assert torch.equal(actor(td[:, 6].clone())["agents", "action"], first)


def test_neighbour_sub_actor_is_torchrl_lstm(actor):
    assert any(isinstance(m, LSTMModule) for m in actor.modules())


def test_actions_are_in_bounds_for_every_network():
    td = rollout()[:, 4]
    sizes, task = observation_sizes(TaskConfig()), TaskConfig()
    for net in (NetworkConfig(), NetworkConfig(egocentric=False, activation="sigmoid")):
        for make in (make_bcddpg_actor, make_mlp_actor):
            action = make(sizes, net, task)(td.clone())["agents", "action"]
            assert action.shape == (2, 6, 2) and action.abs().max() <= 1
        q = make_critic(sizes, net, task)(td.clone())["agents", "state_action_value"]
        assert q.shape == (2, 6, 1)


@pytest.mark.parametrize("critic_activation, critic_layer", [(None, torch.nn.Sigmoid),
                                                              ("relu", torch.nn.ReLU)])
def test_critic_activation_defaults_to_the_actors(critic_activation, critic_layer):
    sizes, task = observation_sizes(TaskConfig()), TaskConfig()
    net = NetworkConfig(activation="sigmoid", critic_activation=critic_activation)
    hidden = (torch.nn.Sigmoid, torch.nn.ReLU)
    layers = {name: {type(m) for m in make(sizes, net, task).modules() if isinstance(m, hidden)}
              for name, make in (("bcddpg", make_bcddpg_actor), ("mlp", make_mlp_actor),
                                 ("critic", make_critic))}
    assert layers == {"bcddpg": {torch.nn.Sigmoid}, "mlp": {torch.nn.Sigmoid},
                      "critic": {critic_layer}}


@pytest.mark.parametrize("squash", [True, False])
def test_sub_actor_proposals_are_squashed_only_when_asked(squash):
    td = rollout()[:, 4]
    torch.manual_seed(0)
    net = NetworkConfig(sub_actor_squash=squash, final_layer_init=None)
    actor = make_bcddpg_actor(observation_sizes(TaskConfig()), net, TaskConfig())
    with torch.no_grad():
        for module in actor.modules():  # large output layers drive linear proposals past 1
            if isinstance(module, torch.nn.Linear) and module.out_features == 2:
                module.weight.mul_(50.0)
        out = actor(td.clone())
    proposals = torch.cat([out["agents", k] for k in ("a_target", "a_neighbours", "a_obstacles")])
    assert (proposals.abs().max() <= 1) == squash
    assert out["agents", "action"].abs().max() <= 1


def test_egocentric_frame_puts_the_heading_on_x():
    heading = torch.tensor([math.pi / 2])
    target = torch.tensor([[0.0, 1.0, 0.3, 0.0]])  # target straight ahead, velocity to the right
    ego = rotate_into_heading(target, torch.cos(heading), torch.sin(heading), 4, (0, 2))
    assert torch.allclose(ego, torch.tensor([[1.0, 0.0, 0.0, -0.3]]), atol=1e-6)


def test_egocentric_observation_of_the_start_formation_sees_the_target_ahead():
    env = FlockingEnv(num_envs=3, seed=2)
    td = env.reset()
    out = EgocentricObservation(["obs_target", "observation"], observation_sizes(env.task))(td)
    ego = out["agents", "ego_obs_target"]
    distance = td["agents", "obs_target"][..., :2].norm(dim=-1)
    assert torch.allclose(ego[..., 0], distance, atol=0.03)
    assert torch.equal(out["agents", "ego_observation"][..., :10], ego)


def test_scales_bring_the_observation_to_order_one():
    td = rollout()
    scales = observation_scales(TaskConfig())
    scaled = td["agents", "observation"] * scales["observation"]
    assert scaled.abs().max() < 40
    present = td["agents", "obs_neighbours"][..., 4] > 0
    nearest = (td["agents", "obs_neighbours"][..., :2] * scales["obs_neighbours"][:2])[present]
    assert nearest.norm(dim=-1).median() > 0.2  # neighbours no longer vanish next to the target


def _obstacle_proposal(actor, td):
    return actor(td.clone())["agents", "a_obstacles"]


def _per_obstacle_actor():
    torch.manual_seed(0)
    net = NetworkConfig(obstacle_encoder="per_obstacle")
    return make_bcddpg_actor(observation_sizes(TaskConfig()), net, TaskConfig())


def _with_obstacles(td, slots):
    """`td` with its first obstacle slots set to `slots` (each [dx, dy, rho, flag]), the rest
    absent; the actor turns the block into its heading frame itself."""
    block = torch.zeros_like(td["agents", "obs_obstacles"]).unflatten(-1, (-1, OBSTACLE_SLOT_SIZE))
    if slots:
        block[..., :len(slots), :] = torch.tensor(slots)
    td = td.clone()
    td["agents", "obs_obstacles"] = block.flatten(-2)
    return td


def test_per_obstacle_encoder_codes_an_obstacle_alike_in_every_slot():
    td = rollout()[:, 4]
    actor = _per_obstacle_actor()
    near, far = [0.05, 0.02, 0.03, 1.0], [-0.1, 0.12, 0.02, 1.0]
    absent = [0.0, 0.0, 0.0, 0.0]
    ordered = _obstacle_proposal(actor, _with_obstacles(td, [near, far, absent]))
    swapped = _obstacle_proposal(actor, _with_obstacles(td, [absent, far, near]))
    assert torch.allclose(ordered, swapped, atol=1e-6)
    flat = make_bcddpg_actor(observation_sizes(TaskConfig()), NetworkConfig(), TaskConfig())
    assert not torch.allclose(_obstacle_proposal(flat, _with_obstacles(td, [near, far, absent])),
                              _obstacle_proposal(flat, _with_obstacles(td, [absent, far, near])))


def test_per_obstacle_encoder_ignores_absent_slots_and_has_gradients_without_obstacles():
    td = rollout()[:, 4]
    actor = _per_obstacle_actor()
    one = [0.05, 0.02, 0.03, 1.0]
    alone = _obstacle_proposal(actor, _with_obstacles(td, [one]))
    junk = _obstacle_proposal(actor, _with_obstacles(td, [one, [0.3, -0.2, 0.04, 0.0]]))
    assert torch.equal(alone, junk)
    empty = actor(_with_obstacles(td, []))
    assert not torch.equal(alone, empty["agents", "a_obstacles"])
    empty["agents", "action"].sum().backward()
    grads = [p.grad for p in actor.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_unknown_obstacle_encoder_is_named():
    with pytest.raises(ValueError, match="obstacle_encoder='pooled'"):
        make_bcddpg_actor(observation_sizes(TaskConfig()), NetworkConfig(obstacle_encoder="pooled"),
                          TaskConfig())
