import math

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs.utils import check_env_specs

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs import FlockingEnv, LayoutError, sample_layouts
from flock_torchrl.envs.layout import parked_obstacle_centre, present_obstacles
from flock_torchrl.task import TaskConfig, TaskConfigError

FAR_TARGET = [0.9, 0.0]


def step(env, td, action):
    td["agents", "action"] = torch.as_tensor(action, dtype=torch.float32).expand(
        *td["agents", "pos"].shape[:2], 2).clone()
    return env.step(td)["next"]


# ---------------------------------------------------------------- motion
def test_heading_mode_full_speed_keeps_heading(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET)
    out = step(env, td, [1.0, 0.0])
    assert torch.allclose(out["agents", "vel"], torch.tensor([[[0.3, 0.0]]]))
    assert torch.allclose(out["agents", "pos"], torch.tensor([[[0.015, 0.0]]]))


def test_heading_mode_min_speed_and_full_left_turn(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, v_min=0.1)
    out = step(env, td, [-1.0, 1.0])
    assert out["agents", "heading"].item() == pytest.approx(math.pi / 6)
    expected = 0.1 * torch.tensor([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    assert torch.allclose(out["agents", "vel"][0, 0], expected, atol=1e-6)


def test_zero_speed_keeps_heading_defined(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET)
    out = step(env, td, [-1.0, 0.5])
    out = step(env, out, [-1.0, 0.5])
    assert torch.equal(out["agents", "vel"], torch.zeros(1, 1, 2))
    assert out["agents", "heading"].item() == pytest.approx(math.pi / 6)


def test_force_mode_follows_eq1_with_speed_clip():
    vel = torch.tensor([[[0.2, 0.0]]])
    heading = torch.zeros(1, 1)
    new_vel, new_heading = dyn.force_mode_velocity(torch.tensor([[[1.0, 0.0]]]), vel, heading,
                                                   max_accel=3.0, v_min=0.0, v_max=0.3, dt=0.05)
    assert torch.allclose(new_vel, torch.tensor([[[0.3, 0.0]]]))  # 0.35 clipped to v_max
    new_vel, new_heading = dyn.force_mode_velocity(torch.tensor([[[0.0, 1.0]]]), vel, heading,
                                                   max_accel=2.0, v_min=0.0, v_max=0.3, dt=0.05)
    assert torch.allclose(new_vel, torch.tensor([[[0.2, 0.1]]]))
    assert new_heading.item() == pytest.approx(math.atan2(0.1, 0.2))


def test_force_mode_env_accelerates_from_start_speed(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, action_mode="force")
    out = step(env, td, [1.0, 0.0])
    assert out["agents", "vel"][0, 0, 0].item() == pytest.approx(0.15 + 3.0 * 0.05)


def test_velocity_lag_approaches_the_commanded_velocity(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, velocity_lag=0.25)
    out = step(env, td, [1.0, 0.0])  # from the start velocity 0.15 towards 0.3
    assert out["agents", "vel"][0, 0, 0].item() == pytest.approx(0.15 + 0.25 * 0.15)
    assert out["agents", "pos"][0, 0, 0].item() == pytest.approx(0.1875 * 0.05)
    for _ in range(30):
        out = step(env, out, [1.0, 0.0])
    assert out["agents", "vel"][0, 0, 0].item() == pytest.approx(0.3, abs=1e-4)


def test_second_order_response_overshoots_and_settles_as_the_closed_form(make_scene):
    """With velocity_omega the velocity follows dv/dt = w, dw/dt = omega^2 (c - v) - 2 zeta
    omega w (underdamped at zeta 0.41: it overshoots by exp(-pi zeta / sqrt(1 - zeta^2))), and
    the position moves by the step's mean velocity."""
    omega, zeta, dt = 15.9, 0.41, 0.05
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, velocity_omega=omega, velocity_zeta=zeta)
    out, speeds, moved = td, [], []  # from the start velocity 0.15 towards 0.3
    for _ in range(40):
        before = out["agents", "pos"][0, 0, 0].item()
        out = step(env, out, [1.0, 0.0])
        speeds.append(out["agents", "vel"][0, 0, 0].item())
        moved.append(out["agents", "pos"][0, 0, 0].item() - before)
    damped = omega * math.sqrt(1 - zeta ** 2)

    def closed_form(t):  # the step response of the same system, from 0.15 at rest (w = 0)
        return 0.3 - 0.15 * math.exp(-zeta * omega * t) * (
            math.cos(damped * t) + zeta * omega / damped * math.sin(damped * t))

    assert speeds == pytest.approx([closed_form((k + 1) * dt) for k in range(40)], abs=1e-5)
    for k in (0, 1, 5):  # the position by the integral of the velocity over each step
        grid = [(k + j / 1000) * dt for j in range(1001)]
        integral = sum(closed_form(a) + closed_form(b) for a, b in zip(grid, grid[1:])) * dt / 2000
        assert moved[k] == pytest.approx(integral, abs=1e-6)
    overshoot = (max(speeds) - 0.3) / 0.15
    assert overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta ** 2)),
                                      abs=0.03)  # sampled once per step, near the peak
    assert speeds[-1] == pytest.approx(0.3, abs=1e-4)
    with pytest.raises(TaskConfigError, match="velocity_lag=0.5 must be 1 with velocity_omega"):
        TaskConfig(velocity_omega=omega, velocity_lag=0.5).validate()
    with pytest.raises(TaskConfigError, match="velocity_omega=-1.0 must be null or a finite"):
        TaskConfig(velocity_omega=-1.0).validate()


def test_command_delay_applies_each_command_that_many_steps_later(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, command_delay_steps=2)
    speeds = []
    out = td
    for action in ([1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0]):
        out = step(env, out, action)
        speeds.append(out["agents", "vel"][0, 0, 0].item())
    # the start velocity for two steps, then full, zero, full speed, two steps after each command
    assert speeds == pytest.approx([0.15, 0.15, 0.3, 0.0, 0.3])
    assert out["agents", "pos"][0, 0, 0].item() == pytest.approx(0.05 * 0.9)


def test_command_delay_and_lag_continue_exactly_from_a_checkpoint():
    def run(env, td, actions):
        for a in actions:
            td["agents", "action"] = a
            td = env.step(td)["next"]
        return td

    env = FlockingEnv(num_envs=3, seed=4, command_delay_steps=3, velocity_lag=0.4)
    actions = torch.rand(12, 3, 6, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    td = run(env, env.reset(), actions[:6])
    state = env.state_dict_for_checkpoint()
    restored = FlockingEnv(num_envs=3, seed=99, command_delay_steps=3, velocity_lag=0.4)
    restored.load_state_dict_from_checkpoint(state)
    assert torch.equal(run(restored, td.clone(), actions[6:])["agents", "pos"],
                       run(env, td.clone(), actions[6:])["agents", "pos"])
    plain = FlockingEnv(num_envs=3, seed=4, velocity_lag=0.4)
    assert not torch.equal(run(plain, plain.reset(), actions[:6])["agents", "pos"],
                           td["agents", "pos"])

    second = FlockingEnv(num_envs=3, seed=4, velocity_omega=15.9, command_delay_steps=1)
    td = run(second, second.reset(), actions[:6])
    state = second.state_dict_for_checkpoint()
    assert state["accel"].abs().sum() > 0  # the response's dv/dt is part of the state
    restored = FlockingEnv(num_envs=3, seed=99, velocity_omega=15.9, command_delay_steps=1)
    restored.load_state_dict_from_checkpoint(state)
    assert torch.equal(run(restored, td.clone(), actions[6:])["agents", "pos"],
                       run(second, td.clone(), actions[6:])["agents", "pos"])


def test_positions_are_clipped_into_the_area(make_scene):
    env, td = make_scene([[[0.995, 0.5]]], [-0.5, 0.5])
    td["agents", "action"] = torch.tensor([[[1.0, 0.0]]])
    env.heading = torch.zeros(1, 1)  # pointing at the wall x = 1
    out = env.step(td)["next"]
    assert out["agents", "pos"][0, 0, 0].item() == 1.0


# ---------------------------------------------------------------- statuses
def test_uav_within_target_radius_arrives_and_stops(make_scene):
    env, td = make_scene([[[0.74, 0.0], [-0.5, 0.5]]], FAR_TARGET)
    out = step(env, td, [1.0, 0.0])  # first UAV heads roughly +x
    assert out["agents", "status"][0, 0].item() == dyn.ARRIVED
    assert torch.equal(out["agents", "vel"][0, 0], torch.zeros(2))
    later = step(env, out, [1.0, 0.0])
    assert torch.equal(later["agents", "pos"][0, 0], out["agents", "pos"][0, 0])
    assert later["agents", "reward"][0, 0].item() == 0.0


def test_close_uavs_both_collide():
    d = dyn.pairwise_distance(torch.tensor([[[0.0, 0.0], [0.019, 0.0], [0.5, 0.0]]]))
    hits = dyn.detect_collisions(d, torch.zeros(1, 3, 0), torch.ones(1, 3, dtype=torch.bool),
                                 d1=0.02, d3=0.02)
    assert hits.with_uav.tolist() == [[True, True, False]]


def test_collision_needs_both_uavs_flying():
    d = dyn.pairwise_distance(torch.tensor([[[0.0, 0.0], [0.01, 0.0]]]))
    hits = dyn.detect_collisions(d, torch.zeros(1, 2, 0), torch.tensor([[True, False]]),
                                 d1=0.02, d3=0.02)
    assert not hits.with_uav.any()


def test_obstacle_surface_within_d3_collides(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, obstacle_pos=[[[0.13, 0.0]]],
                         obstacle_radius=[[0.1]])
    out = step(env, td, [1.0, 0.0])  # surface distance 0.13 - 0.015 - 0.1 = 0.015 < 0.02
    assert out["agents", "status"].item() == dyn.COLLIDED
    assert out["agents", "has_collided"].item()
    assert out["agents", "reward"].item() == pytest.approx(100 * 0.015 - 50 - 1, abs=1e-3)


def test_arrival_and_collision_in_the_same_step_is_a_collision(make_scene):
    env, td = make_scene([[[0.74, 0.0], [0.755, 0.03]]], FAR_TARGET)
    env.heading = torch.tensor([[0.0, -math.pi / 2]])  # second UAV flies into the first
    td["agents", "action"] = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    out = env.step(td)["next"]
    assert out["agents", "status"].tolist() == [[dyn.COLLIDED, dyn.COLLIDED]]


def test_without_crashes_a_colliding_uav_keeps_flying_and_pays_every_step(make_scene):
    env, td = make_scene([[[0.0, 0.0], [0.0, 0.01]]], FAR_TARGET, crash_on_collision=False)
    out = step(env, td, [-1.0, 0.0])
    out = step(env, out, [-1.0, 0.0])
    assert out["agents", "status"].tolist() == [[dyn.FLYING, dyn.FLYING]]
    assert out["agents", "has_collided"].all()
    assert torch.allclose(out["agents", "reward"].squeeze(-1),
                          torch.full((1, 2), -50.0 - 1.0))


# ---------------------------------------------------------------- neighbours
def test_neighbours_are_the_k_nearest_flying_uavs():
    pos = torch.tensor([[[0.0, 0.0], [0.03, 0.0], [0.05, 0.0], [0.1, 0.0]]])
    flying = torch.tensor([[True, False, True, True]])
    nb = dyn.nearest_flying(dyn.pairwise_distance(pos), flying, k=2)
    assert nb.index[0, 0].tolist() == [2, 3]
    assert nb.present.all()


def test_neighbour_slots_empty_when_too_few_fly():
    pos = torch.tensor([[[0.0, 0.0], [0.03, 0.0], [0.05, 0.0]]])
    nb = dyn.nearest_flying(dyn.pairwise_distance(pos), torch.tensor([[True, False, True]]), k=2)
    assert nb.present[0, 0].tolist() == [True, False]


def test_observation_blocks_of_a_hand_built_scene(make_scene):
    env, td = make_scene([[[0.0, 0.0], [0.03, 0.0], [-0.5, -0.5]]], [0.5, 0.0],
                         obstacle_pos=[[[0.0, 0.3], [0.0, -0.9]]], obstacle_radius=[[0.1, 0.05]])
    agents = td["agents"]
    s_f = agents["obs_target"][0, 0]
    assert torch.allclose(s_f[:2], torch.tensor([0.5, 0.0]))
    assert torch.allclose(s_f[6:], torch.tensor([1.0, 1.0, 1.0, 1.0]))
    s_c = agents["obs_neighbours"][0, 0].reshape(2, 5)
    assert torch.allclose(s_c[0, :2], torch.tensor([0.03, 0.0]))
    assert s_c[0, 4] == 1 and s_c[1, 4] == 1
    assert torch.allclose(s_c[1, :2], torch.tensor([-0.5, -0.5]))
    s_o = agents["obs_obstacles"][0, 0].reshape(3, 4)
    assert torch.allclose(s_o[0], torch.tensor([0.0, 0.3, 0.1, 1.0]))  # surface 0.2 < 0.25
    assert torch.equal(s_o[1:], torch.zeros(2, 4))  # the other is out of range, the third absent
    full = torch.cat([agents[k] for k in ("obs_target", "obs_neighbours", "obs_obstacles")], -1)
    assert torch.equal(agents["observation"], full)


# ---------------------------------------------------------------- rewards
def test_approach_reward_is_progress_towards_target(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET)
    out = step(env, td, [1.0, 0.0])
    terms = 100 * 0.015 - 1.0  # no neighbour, no wall, no collision
    assert out["agents", "reward"].item() == pytest.approx(terms, abs=1e-4)


def test_connectivity_reward_needs_every_neighbour_in_band():
    pos = torch.tensor([[[0.0, 0.0], [0.03, 0.0], [0.0, 0.035], [0.5, 0.5]]])
    d = dyn.pairwise_distance(pos)
    nb = dyn.nearest_flying(d, torch.ones(1, 4, dtype=torch.bool), k=2)
    ok = dyn.connectivity_satisfied(nb, d1=0.02, d2=0.04)
    assert ok[0].tolist() == [True, False, False, False]  # UAV 1's second neighbour is 0.046 away


def test_connectivity_reward_is_zero_without_neighbours():
    nb = dyn.nearest_flying(dyn.pairwise_distance(torch.zeros(1, 1, 2)),
                            torch.ones(1, 1, dtype=torch.bool), k=2)
    assert not dyn.connectivity_satisfied(nb, 0.02, 0.04).any()


def test_boundary_reward_grows_inside_the_margin():
    hor, ver = dyn.boundary_intrusion(torch.tensor([[[0.95, -0.5], [0.0, -0.97]]]), 1.0, 0.1)
    assert torch.allclose(hor, torch.tensor([[-0.05, 0.0]]))
    assert torch.allclose(ver, torch.tensor([[0.0, -0.07]]))


def test_reward_terms_sum_for_a_scene():
    weights = TaskConfig().rewards
    prev = torch.tensor([[[0.0, 0.0], [0.03, 0.0]]])
    pos = torch.tensor([[[0.01, 0.0], [0.04, 0.0]]])
    collisions = dyn.Collisions(torch.tensor([[False, False]]), torch.tensor([[False, True]]))
    terms = dyn.reward_terms(prev, pos, torch.tensor([[1.0, 0.0]]), collisions,
                             torch.tensor([[True, False]]), torch.tensor([[True, True]]),
                             weights, 1.0)
    assert torch.allclose(terms["approach"], torch.tensor([[1.0, 1.0]]), atol=1e-4)
    assert terms["collision"].tolist() == [[0.0, -50.0]]
    assert terms["connectivity"].tolist() == [[1.0, 0.0]]
    assert terms["step"].tolist() == [[-1.0, -1.0]]


def test_behaviour_rewards_split_the_reward_by_what_each_part_judges():
    weights = TaskConfig().rewards
    prev = torch.tensor([[[0.0, 0.0], [0.03, 0.0], [0.5, 0.0]]])
    pos = torch.tensor([[[0.01, 0.0], [0.04, 0.0], [0.95, 0.0]]])
    # UAV 0 connected, UAV 1 hits a UAV and an obstacle, UAV 2 inside the wall margin
    collisions = dyn.Collisions(torch.tensor([[False, True, False]]),
                                torch.tensor([[False, True, False]]))
    active = torch.tensor([[True, True, True]])
    terms = dyn.reward_terms(prev, pos, torch.tensor([[1.0, 0.0]]), collisions,
                             torch.tensor([[True, False, False]]), active, weights, 1.0)
    split = dyn.behaviour_rewards(terms, collisions, weights, active)
    assert dyn.BEHAVIOURS == ("target", "neighbours", "obstacles")
    assert torch.allclose(split.sum(-1), sum(terms.values()))
    approach = terms["approach"][0]
    assert torch.allclose(split[0, :, 0], approach - 1 + torch.tensor([0.0, 0.0, -0.5]),
                          atol=1e-4)  # r1 + r4 + r5: 10 x (0.05 - 0.1) at UAV 2
    assert split[0, :, 1].tolist() == [1.0, -50.0, 0.0]  # r3, UAV collision
    assert split[0, :, 2].tolist() == [0.0, -50.0, 0.0]  # obstacle collision


def test_the_env_reports_the_step_reward_split_by_behaviour(make_scene):
    env, td = make_scene([[[0.0, 0.0]]], FAR_TARGET, obstacle_pos=[[[0.13, 0.0]]],
                         obstacle_radius=[[0.1]])
    assert td["agents", "behaviour_reward"].abs().sum() == 0  # nothing earned at a reset
    out = step(env, td, [1.0, 0.0])  # hits the obstacle, as in the test above
    split = out["agents", "behaviour_reward"][0, 0]
    assert split.tolist() == pytest.approx([100 * 0.015 - 1, 0.0, -50.0], abs=1e-3)
    assert split.sum().item() == pytest.approx(out["agents", "reward"].item(), abs=1e-5)
    rollout = FlockingEnv(num_envs=4, seed=3).rollout(60, break_when_any_done=False)
    assert torch.allclose(rollout["next", "agents", "behaviour_reward"].sum(-1, keepdim=True),
                          rollout["next", "agents", "reward"], atol=1e-4)


# ---------------------------------------------------------------- episode end and resets
def test_truncation_at_the_step_limit_marks_every_uav_done(make_scene):
    env, td = make_scene([[[0.0, 0.0], [0.0, 0.038]]], FAR_TARGET, max_steps=3)
    for _ in range(3):
        assert not td["done"].any()
        td = step(env, td, [-1.0, 0.0])
    assert td["truncated"].all() and not td["terminated"].any()
    assert td["agents", "done"].all() and not td["agents", "terminated"].any()


def test_episode_terminates_when_no_uav_flies(make_scene):
    env, td = make_scene([[[0.74, 0.0]]], FAR_TARGET)
    out = step(env, td, [1.0, 0.0])
    assert out["terminated"].all() and out["done"].all() and not out["truncated"].any()
    assert out["agents", "terminated"].all()


def test_partial_reset_restarts_only_flagged_episodes():
    env = FlockingEnv(num_envs=3, seed=0)
    td = env.reset()
    td = step(env, td, [0.0, 0.0])
    before = td["agents", "pos"].clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td, set_state=False)
    assert torch.equal(out["agents", "pos"][[0, 2]], before[[0, 2]])
    assert not torch.equal(out["agents", "pos"][1], before[1])
    assert out["step_count"].squeeze(-1).tolist() == [1, 0, 1]


def test_explicit_layout_is_replayed(make_scene):
    env = FlockingEnv(num_envs=2, seed=3)
    first = env.reset()
    replay = env.reset(first.select("target_pos", "obstacle_pos", "obstacle_radius",
                                    ("agents", "pos")), set_state=True)
    for key in ("target_pos", "obstacle_pos", "obstacle_radius", ("agents", "pos"),
                ("agents", "observation")):
        assert torch.equal(replay[key], first[key])


def test_start_formation_is_compact_and_heads_to_target():
    env = FlockingEnv(num_envs=64, seed=1)
    td = env.reset()
    pos = td["agents", "pos"]
    d = dyn.pairwise_distance(pos) + torch.eye(6) * 9
    assert d.amin((-1, -2)).min() >= 0.038 - 1e-5
    towards = td["target_pos"] - pos.mean(-2)
    expected = torch.atan2(towards[:, 1], towards[:, 0])
    assert torch.allclose(td["agents", "heading"], expected[:, None].expand(-1, 6), atol=1e-5)
    speed = td["agents", "vel"].norm(dim=-1)
    assert torch.allclose(speed, torch.full_like(speed, 0.15))


def test_layouts_respect_distances():
    task = TaskConfig()
    gen = torch.Generator().manual_seed(0)
    lay = sample_layouts(task, 256, gen)
    start = lay.agent_pos.mean(-2)
    dist = (lay.target_pos - start).norm(dim=-1)
    assert ((dist > 1.2 - 0.05) & (dist < 1.6 + 0.05)).all()
    centres = (lay.obstacle_pos.unsqueeze(-2) - lay.obstacle_pos.unsqueeze(-3)).norm(dim=-1)
    gaps = centres - lay.obstacle_radius.unsqueeze(-1) - lay.obstacle_radius.unsqueeze(-2)
    gaps = gaps + torch.eye(6) * 9
    assert gaps.min() >= 0.06 - 1e-5
    surface = dyn.obstacle_surface_distance(lay.agent_pos, lay.obstacle_pos, lay.obstacle_radius)
    assert surface.min() >= 0.1 - 1e-5
    to_target = (lay.obstacle_pos - lay.target_pos[:, None]).norm(dim=-1) - lay.obstacle_radius
    assert to_target.min() >= 0.15 + 0.1 - 1e-5
    assert (lay.obstacle_pos.abs() + lay.obstacle_radius[..., None] <= 1 + 1e-6).all()


def test_ten_obstacles_can_be_placed():
    env = FlockingEnv(num_envs=64, n_obstacles=10, seed=0)
    assert env.reset()["obstacle_pos"].shape == (64, 10, 2)


def test_mixed_obstacle_counts_place_some_and_park_the_rest():
    task = TaskConfig(n_obstacles=10, n_obstacles_min=5)
    lay = sample_layouts(task, 3000, torch.Generator().manual_seed(0))
    counts = present_obstacles(lay.obstacle_radius)
    share = torch.bincount(counts, minlength=11)[5:] / 3000
    assert counts.min() == 5 and counts.max() == 10
    assert (share - 1 / 6).abs().max() < 0.03  # uniform: redraws keep each layout's count
    slot = torch.arange(10)
    placed = slot < counts[:, None]
    assert (lay.obstacle_radius[placed] >= task.obstacle_radius_min).all()
    assert (lay.obstacle_radius[~placed] == 0).all()
    assert (lay.obstacle_pos[~placed] == parked_obstacle_centre(task)).all()
    again = sample_layouts(task, 3000, torch.Generator().manual_seed(0))
    assert torch.equal(again.obstacle_pos, lay.obstacle_pos)


def test_protocol_task_fixes_the_count_and_crashes():
    mixed = TaskConfig(n_obstacles=10, n_obstacles_min=5, crash_on_collision=False, v_max=0.2)
    task = mixed.protocol_task(3)  # below the mix's minimum: the mix is dropped, not checked
    assert (task.n_obstacles, task.n_obstacles_min, task.crash_on_collision) == (3, None, True)
    assert task.v_max == 0.2
    assert (present_obstacles(sample_layouts(task, 50, torch.Generator()).obstacle_radius)
            == 3).all()


def test_parked_obstacles_are_never_seen_or_hit():
    task = TaskConfig(n_obstacles=10, n_obstacles_min=0, crash_on_collision=False)
    env = FlockingEnv(num_envs=256, seed=3, task=task)
    td = env.rollout(60, break_when_any_done=False)
    counts = present_obstacles(td["obstacle_radius"][:, 0])
    assert counts.min() == 0 and counts.max() == 10
    flags = td["next", "agents", "obs_obstacles"].unflatten(-1, (3, dyn.OBSTACLE_SLOT_SIZE))
    seen = (flags[..., dyn.OBSTACLE_FLAG] > 0).sum(-1)  # [B, T, N]
    # every UAV of an empty layout sees nothing; elsewhere no more than the placed ones
    assert (seen[counts == 0] == 0).all()
    assert (seen <= counts.clamp(max=3)[:, None, None]).all()
    surface = dyn.obstacle_surface_distance(td["next", "agents", "pos"].flatten(1, 2),
                                            td["obstacle_pos"][:, 0], td["obstacle_radius"][:, 0])
    parked = torch.arange(10) >= counts[:, None]  # [B, M]
    assert (surface.transpose(1, 2)[parked] > 1 + task.obstacle_sensing_range).all()


def test_unplaceable_layout_raises_naming_the_parameters():
    task = TaskConfig(n_obstacles=9, obstacle_lateral_offset=0.1, layout_max_redraws=3)
    with pytest.raises(LayoutError, match="n_obstacles=9"):
        sample_layouts(task, 4, torch.Generator().manual_seed(0))


# ---------------------------------------------------------------- torchrl integration
def test_check_env_specs_passes():
    check_env_specs(FlockingEnv(num_envs=4, seed=0))
    check_env_specs(FlockingEnv(num_envs=2, n_agents=3, n_obstacles=0, action_mode="force"))


def test_same_seed_gives_the_same_rollout():
    def run():
        env = FlockingEnv(num_envs=4, seed=7)
        torch.manual_seed(0)
        return env.rollout(30, break_when_any_done=False)

    a, b = run(), run()
    assert torch.equal(a["next", "agents", "pos"], b["next", "agents", "pos"])
    assert torch.equal(a["next", "agents", "reward"], b["next", "agents", "reward"])


def test_collector_fills_a_replay_buffer():
    env = FlockingEnv(num_envs=8, seed=0, max_steps=20)
    collector = Collector(env, policy=None, frames_per_batch=8 * 25, total_frames=8 * 50)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16)
    resets = 0
    for batch in collector:
        assert batch.batch_size == (8, 25)
        resets += int(batch["next", "done"].sum())
        buffer.extend(batch.reshape(-1))
    collector.shutdown()
    assert resets >= 8  # every episode ended at least once (20-step limit) and was restarted
    assert len(buffer) == 400
    sample = buffer.sample()
    assert sample["next", "agents", "reward"].shape == (16, 6, 1)


def test_agent_level_reset_key_is_ignored():
    env = FlockingEnv(num_envs=2, seed=0)
    td = env.reset()
    td = step(env, td, [0.0, 0.0])
    before = td["agents", "pos"].clone()
    td["agents", "_reset"] = torch.ones(2, 6, 1, dtype=torch.bool)
    td["_reset"] = torch.zeros(2, 1, dtype=torch.bool)
    assert torch.equal(env.reset(td, set_state=False)["agents", "pos"], before)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda():
    env = FlockingEnv(num_envs=16, seed=0, device="cuda")
    td = env.rollout(20, break_when_any_done=False)
    assert td.device.type == "cuda"
    check_env_specs(env)


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("override, name", [
    ({"n_agents": 0}, "n_agents"), ({"n_obstacles": -1}, "n_obstacles"),
    ({"v_min": 0.5}, "v_min"), ({"dt": 0.0}, "dt"), ({"uav_radius": -0.01}, "uav_radius"),
    ({"obstacle_radius_min": 0.0}, "obstacle_radius_min"),
    ({"target_radius": 0.0}, "target_radius"), ({"action_mode": "thrust"}, "action_mode"),
    ({"n_obstacles": 60}, "n_obstacles"), ({"d1": 0.05}, "d1"), ({"max_steps": 0}, "max_steps"),
    ({"velocity_lag": 0.0}, "velocity_lag"), ({"velocity_lag": 1.5}, "velocity_lag"),
    ({"command_delay_steps": -1}, "command_delay_steps"),
    ({"command_delay_steps": 1.5}, "command_delay_steps"),
    ({"n_obstacles_min": 7}, "n_obstacles_min"), ({"n_obstacles_min": -1}, "n_obstacles_min"),
    ({"n_obstacles_min": 2.5}, "n_obstacles_min"),
])
def test_bad_task_values_are_named_before_any_work(override, name):
    with pytest.raises(TaskConfigError, match=name):
        FlockingEnv(num_envs=1, **{"n_agents": 6, "n_obstacles": 6, **override})


def test_unknown_task_parameter_is_named():
    with pytest.raises(TaskConfigError, match="wind"):
        FlockingEnv(num_envs=1, wind=3.0)


def test_bad_num_envs_is_named():
    with pytest.raises(TaskConfigError, match="num_envs"):
        FlockingEnv(num_envs=0)


def test_counts_come_from_a_given_task():
    env = FlockingEnv(num_envs=2, task=TaskConfig(n_agents=4, n_obstacles=8))
    td = env.reset()
    assert td["agents", "pos"].shape == (2, 4, 2) and td["obstacle_pos"].shape == (2, 8, 2)


def test_unplaceable_obstacle_count_fails_at_construction():
    with pytest.raises(LayoutError, match="n_obstacles=9"):
        FlockingEnv(num_envs=1, n_obstacles=9, obstacle_lateral_offset=0.1, layout_max_redraws=3)


def test_layout_pool_serves_distinct_layouts_and_survives_a_checkpoint():
    env = FlockingEnv(num_envs=2, seed=0, layout_pool_size=5)
    first = env.reset()["target_pos"].clone()
    state = env.state_dict_for_checkpoint()
    second = env.reset()["target_pos"]
    assert not torch.equal(first, second)
    twin = FlockingEnv(num_envs=2, seed=99, layout_pool_size=5)
    twin.load_state_dict_from_checkpoint(state)
    assert torch.equal(twin.reset()["target_pos"], second)
    assert torch.equal(twin.reset()["target_pos"], env.reset()["target_pos"])  # pool refilled
