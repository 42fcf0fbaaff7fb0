"""`FlockingEnv`: B flocking episodes of N UAVs stepped at once, as a TorchRL `EnvBase`."""

from __future__ import annotations

from dataclasses import fields

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs.layout import Layouts, sample_layouts
from flock_torchrl.task import TaskConfig, TaskConfigError

LAYOUT_KEYS = ("target_pos", "obstacle_pos", "obstacle_radius", ("agents", "pos"))
# taken from the tensordict too by reset(td, set_state=True, set_motion=True), where present
MOTION_KEYS = (("agents", "vel"), ("agents", "heading"), ("agents", "status"), ("agents", "accel"))


class FlockingEnv(EnvBase):
    """The flocking task of docs/task.md for `num_envs` parallel episodes.

    Group `agents` holds N UAVs. Every tensordict carries the observation blocks
    (`("agents", "obs_target" | "obs_neighbours" | "obs_obstacles" | "observation")`) and the true
    state (`("agents", "pos" | "vel" | "heading" | "status" | "has_collided")`, `"target_pos"`,
    `"obstacle_pos"`, `"obstacle_radius"`, `"step_count"`). `reset(td, set_state=True)` starts the
    episodes from the layout in `td`; `"_reset"` `[B, 1]` restarts only the flagged episodes.
    `reset(td, set_state=True, set_motion=True)` also takes the `MOTION_KEYS` that `td` holds
    (velocity, heading, status, and dv/dt for `task.velocity_omega`) instead of the start values:
    a mid-flight state, as the digital twin's mirror needs.

    Args:
        num_envs: B, episodes stepped at once.
        n_agents, n_obstacles: N and M (None: those of `task`, 6 and 6 by default).
        seed: seed of the layout generator (None: torch's default seed draw).
        device: where every tensor lives.
        task: a `TaskConfig` to start from (default: TASK_SPEC's defaults).
        layout_pool_size: layouts drawn at once and served to later resets; drawing one
            costs about as much as drawing 64, and partial resets need one or two at a time.
        **task_overrides: any other `TaskConfig` field, e.g. `crash_on_collision=False`.

    Example:
        >>> env = FlockingEnv(num_envs=4, seed=0)
        >>> td = env.rollout(10)
        >>> td["next", "agents", "pos"].shape
        torch.Size([4, 10, 6, 2])
    """

    _supports_set_state = True

    def __init__(self, num_envs: int = 1, n_agents: int | None = None,
                 n_obstacles: int | None = None, seed: int | None = None,
                 device: str | torch.device = "cpu", task: TaskConfig | None = None,
                 layout_pool_size: int = 64, **task_overrides):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise TaskConfigError(f"num_envs={num_envs!r} must be an int >= 1")
        if not isinstance(layout_pool_size, int) or layout_pool_size < 1:
            raise TaskConfigError(f"layout_pool_size={layout_pool_size!r} must be an int >= 1")
        self.layout_pool_size = layout_pool_size
        self._layout_pool: Layouts | None = None
        self._layout_pool_used = 0
        base = task if task is not None else TaskConfig()
        if n_agents is not None:
            task_overrides["n_agents"] = n_agents
        if n_obstacles is not None:
            task_overrides["n_obstacles"] = n_obstacles
        self.task = base.replace(**task_overrides)
        n_agents, n_obstacles = self.task.n_agents, self.task.n_obstacles
        # an obstacle count that passes the area bound may still not place: fail here, not at
        # the first reset (LayoutError names the parameters)
        sample_layouts(self.task, 1, torch.Generator().manual_seed(0))
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs, self.n_agents, self.n_obstacles = num_envs, n_agents, n_obstacles
        self._generator = torch.Generator(device=self.device)
        self._generator.seed() if seed is None else self._generator.manual_seed(seed)
        self._make_specs()
        self._allocate_state()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        b, n, m = self.num_envs, self.n_agents, self.n_obstacles
        sizes = dyn.observation_sizes(self.task)
        agent_obs = {key: Unbounded(shape=(b, n, size), device=self.device)
                     for key, size in sizes.items()}
        agent_obs["pos"] = Bounded(-self.task.arena_half_size, self.task.arena_half_size,
                                   shape=(b, n, 2), device=self.device)
        agent_obs["vel"] = Unbounded(shape=(b, n, 2), device=self.device)
        agent_obs["heading"] = Unbounded(shape=(b, n), device=self.device)
        agent_obs["status"] = Categorical(3, shape=(b, n), dtype=torch.long, device=self.device)
        agent_obs["has_collided"] = Categorical(2, shape=(b, n), dtype=torch.bool,
                                                device=self.device)
        # the last step's reward split by behaviour (dyn.behaviour_rewards); zero after a reset
        agent_obs["behaviour_reward"] = Unbounded(shape=(b, n, len(dyn.BEHAVIOURS)),
                                                  device=self.device)
        layout = {
            "target_pos": Unbounded(shape=(b, 2), device=self.device),
            "obstacle_pos": Unbounded(shape=(b, m, 2), device=self.device),
            "obstacle_radius": Unbounded(shape=(b, m), device=self.device),
        }
        self.observation_spec = Composite(
            agents=Composite(agent_obs, shape=(b, n)),
            step_count=Bounded(0, self.task.max_steps, shape=(b, 1), dtype=torch.long,
                               device=self.device),
            **layout, shape=(b,), device=self.device)
        self.state_spec = Composite(
            agents=Composite(pos=agent_obs["pos"].clone(), shape=(b, n)),
            **{k: v.clone() for k, v in layout.items()}, shape=(b,), device=self.device)
        self.action_spec = Composite(
            agents=Composite(action=Bounded(-1.0, 1.0, shape=(b, n, 2), device=self.device),
                             shape=(b, n)), shape=(b,), device=self.device)
        self.reward_spec = Composite(
            agents=Composite(reward=Unbounded(shape=(b, n, 1), device=self.device),
                             shape=(b, n)), shape=(b,), device=self.device)

        def flag(*shape):
            return Categorical(2, shape=shape, dtype=torch.bool, device=self.device)

        self.done_spec = Composite(
            done=flag(b, 1), terminated=flag(b, 1), truncated=flag(b, 1),
            agents=Composite(done=flag(b, n, 1), terminated=flag(b, n, 1), shape=(b, n)),
            shape=(b,), device=self.device)

    def _allocate_state(self) -> None:
        b, n, m, dev = self.num_envs, self.n_agents, self.n_obstacles, self.device
        self.pos = torch.zeros(b, n, 2, device=dev)
        self.vel = torch.zeros(b, n, 2, device=dev)
        self.heading = torch.zeros(b, n, device=dev)
        self.status = torch.full((b, n), dyn.COLLIDED, dtype=torch.long, device=dev)
        self.has_collided = torch.zeros(b, n, dtype=torch.bool, device=dev)
        self.target_pos = torch.zeros(b, 2, device=dev)
        self.obstacle_pos = torch.zeros(b, m, 2, device=dev)
        self.obstacle_radius = torch.zeros(b, m, device=dev)
        self.step_count = torch.zeros(b, dtype=torch.long, device=dev)
        # commanded velocities not yet in effect, oldest first (task.command_delay_steps)
        self.pending_vel = torch.zeros(b, n, self.task.command_delay_steps, 2, device=dev)
        self.accel = torch.zeros(b, n, 2, device=dev)  # dv/dt, with task.velocity_omega
        self._second_order = None  # its one-step maps, made at the first step

    # ------------------------------------------------------------------ seeding and state
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))
        self._layout_pool, self._layout_pool_used = None, 0

    def _draw_layouts(self, count: int) -> Layouts:
        """`count` fresh layouts from the pool, refilled from the generator when it runs out."""
        pool, used = self._layout_pool, self._layout_pool_used
        if pool is None or pool.target_pos.shape[0] - used < count:
            pool = sample_layouts(self.task, max(count, self.layout_pool_size), self._generator,
                                  self.device)
            used = 0
        self._layout_pool, self._layout_pool_used = pool, used + count
        return Layouts(*(getattr(pool, f.name)[used:used + count] for f in fields(Layouts)))

    def state_dict_for_checkpoint(self) -> dict:
        """Everything needed to continue these episodes exactly: state tensors and RNG state."""
        names = ("pos", "vel", "heading", "status", "has_collided", "target_pos", "obstacle_pos",
                 "obstacle_radius", "step_count", "pending_vel", "accel")
        state = {name: getattr(self, name).clone() for name in names}
        state["generator"] = self._generator.get_state()
        pool = self._layout_pool
        state["layout_pool"] = None if pool is None else {
            f.name: getattr(pool, f.name).clone() for f in fields(Layouts)}
        state["layout_pool_used"] = self._layout_pool_used
        return state

    def load_state_dict_from_checkpoint(self, state: dict) -> None:
        """Restore what `state_dict_for_checkpoint` returned."""
        for name, value in state.items():
            if name == "generator":
                self._generator.set_state(value)
            elif name == "layout_pool":
                self._layout_pool = None if value is None else Layouts(
                    **{k: v.to(self.device) for k, v in value.items()})
            elif name == "layout_pool_used":
                self._layout_pool_used = int(value)
            else:
                current = getattr(self, name)
                if current.shape != value.shape:
                    raise ValueError(f"checkpointed env state {name} has shape "
                                     f"{tuple(value.shape)}, this env has {tuple(current.shape)}")
                setattr(self, name, value.to(current.device, current.dtype).clone())

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(self.num_envs)
        idx = (torch.arange(self.num_envs, device=self.device) if mask is None
               else mask.nonzero().squeeze(-1))
        if idx.numel():
            motion = {}
            if kwargs.get("set_state") and tensordict is not None:
                layouts = self._layouts_from(tensordict, idx)
                if kwargs.get("set_motion"):
                    present = tensordict.keys(include_nested=True)
                    motion = {key[-1]: tensordict.get(key)[idx].to(self.device)
                              for key in MOTION_KEYS if key in present}
            else:
                layouts = self._draw_layouts(idx.numel())
            self._start_episodes(idx, layouts, motion)
        return self._observe()

    def _layouts_from(self, tensordict: TensorDictBase, idx: torch.Tensor) -> Layouts:
        missing = [k for k in LAYOUT_KEYS if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"reset(set_state=True) needs the layout keys {LAYOUT_KEYS}; "
                           f"missing {missing}")
        return Layouts(tensordict.get("target_pos")[idx].to(self.device),
                       tensordict.get(("agents", "pos"))[idx].to(self.device),
                       tensordict.get("obstacle_pos")[idx].to(self.device),
                       tensordict.get("obstacle_radius")[idx].to(self.device))

    def _start_episodes(self, idx: torch.Tensor, layouts: Layouts,
                        motion: dict[str, torch.Tensor] | None = None) -> None:
        towards = layouts.target_pos - layouts.agent_pos.mean(-2)
        heading = torch.atan2(towards[:, 1], towards[:, 0]).unsqueeze(-1).expand(-1, self.n_agents)
        speed = self.task.start_speed_fraction * self.task.v_max
        values = {"pos": layouts.agent_pos, "heading": heading,
                  "vel": torch.stack((torch.cos(heading), torch.sin(heading)), -1) * speed,
                  "status": dyn.FLYING, "has_collided": False, "target_pos": layouts.target_pos,
                  "obstacle_pos": layouts.obstacle_pos, "obstacle_radius": layouts.obstacle_radius,
                  "step_count": 0, "accel": 0.0, **(motion or {})}
        # until the first command takes effect the UAVs keep the velocity they start with
        values["pending_vel"] = torch.as_tensor(values["vel"], dtype=self.vel.dtype,
                                                device=self.device).unsqueeze(-2).expand(
            -1, -1, self.task.command_delay_steps, -1)
        for name, value in values.items():
            current = getattr(self, name)
            # out of place: tensordicts returned earlier share these tensors
            setattr(self, name, current.index_put((idx,), torch.as_tensor(
                value, dtype=current.dtype, device=self.device)))

    # ------------------------------------------------------------------ step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        task = self.task
        action = tensordict.get(("agents", "action"))
        active = self.status == dyn.FLYING
        if task.action_mode == "heading":
            vel, heading = dyn.heading_mode_velocity(action, self.heading, task.v_min, task.v_max,
                                                     task.theta_max)
        else:
            vel, heading = dyn.force_mode_velocity(action, self.vel, self.heading, task.max_accel,
                                                   task.v_min, task.v_max, task.dt)
        if task.command_delay_steps:
            queued = torch.cat((self.pending_vel, vel.unsqueeze(-2)), dim=-2)
            vel, self.pending_vel = queued[..., 0, :], queued[..., 1:, :]
        if task.velocity_omega is not None:  # step_vel: what the position moves by
            vel, step_vel, accel = dyn.second_order_response(
                vel, self.vel, self.accel, self._second_order_maps())
        else:
            if task.velocity_lag < 1:
                vel = self.vel + task.velocity_lag * (vel - self.vel)
            step_vel = vel
        prev_pos = self.pos
        moving = active.unsqueeze(-1)
        vel = torch.where(moving, vel, torch.zeros_like(vel))
        pos = torch.where(moving, dyn.advance_positions(prev_pos, step_vel, task.dt,
                                                        task.arena_half_size), prev_pos)
        uav_distance = dyn.pairwise_distance(pos)
        surface = dyn.obstacle_surface_distance(pos, self.obstacle_pos, self.obstacle_radius)
        collisions = dyn.detect_collisions(uav_distance, surface, active, task.d1, task.d3)
        status = dyn.update_status(self.status, pos, self.target_pos, task.target_radius,
                                   collisions, task.crash_on_collision)
        stopped = (status != dyn.FLYING).unsqueeze(-1)
        self.pos, self.heading, self.status = pos, torch.where(active, heading, self.heading), status
        self.vel = torch.where(stopped, torch.zeros_like(vel), vel)
        if task.velocity_omega is not None:  # else accel stays zero
            self.accel = torch.where(stopped | ~moving, torch.zeros_like(accel), accel)
        self.has_collided = self.has_collided | collisions.any
        self.step_count = self.step_count + 1
        selected = self._select_neighbours(uav_distance)
        terms = dyn.step_reward_terms(task, prev_pos, pos, self.target_pos, collisions, selected,
                                      active)
        out = self._observe(uav_distance, surface, selected,
                            dyn.behaviour_rewards(terms, collisions, task.rewards, active))
        out.set(("agents", "reward"), sum(terms.values()).unsqueeze(-1))
        return out

    def _second_order_maps(self) -> tuple[torch.Tensor, torch.Tensor]:
        """`dyn.second_order_maps` of this task, made once."""
        if self._second_order is None:
            self._second_order = dyn.second_order_maps(
                self.task.velocity_omega, self.task.velocity_zeta, self.task.dt, self.device)
        return self._second_order

    # ------------------------------------------------------------------ observation
    def _select_neighbours(self, uav_distance: torch.Tensor) -> dyn.Neighbours:
        return dyn.select_neighbours(self.task, uav_distance, self.status == dyn.FLYING)

    def _observe(self, uav_distance: torch.Tensor | None = None,
                 surface: torch.Tensor | None = None,
                 selected: dyn.Neighbours | None = None,
                 behaviour_reward: torch.Tensor | None = None) -> TensorDict:
        task = self.task
        if uav_distance is None:
            uav_distance = dyn.pairwise_distance(self.pos)
            surface = dyn.obstacle_surface_distance(self.pos, self.obstacle_pos,
                                                    self.obstacle_radius)
            selected = self._select_neighbours(uav_distance)
        observed = dyn.first_neighbours(selected, task.k_observed_neighbours)
        blocks = dyn.observation_blocks(task, self.pos, self.vel, self.heading, self.target_pos,
                                        self.obstacle_pos, self.obstacle_radius, observed, surface)
        flying = self.status == dyn.FLYING
        terminated = ~flying.any(-1, keepdim=True)
        truncated = (self.step_count >= task.max_steps).unsqueeze(-1) & ~terminated
        agent_terminated = (~flying).unsqueeze(-1)
        b, n = self.num_envs, self.n_agents
        agents = TensorDict(
            {**blocks, "pos": self.pos, "vel": self.vel, "heading": self.heading,
             "status": self.status, "has_collided": self.has_collided,
             "behaviour_reward": (self.pos.new_zeros((b, n, len(dyn.BEHAVIOURS)))
                                  if behaviour_reward is None else behaviour_reward),
             "terminated": agent_terminated,
             "done": agent_terminated | truncated.unsqueeze(-1).expand(b, n, 1)},
            batch_size=(b, n), device=self.device)
        return TensorDict(
            {"agents": agents, "target_pos": self.target_pos, "obstacle_pos": self.obstacle_pos,
             "obstacle_radius": self.obstacle_radius, "step_count": self.step_count.unsqueeze(-1),
             "terminated": terminated, "truncated": truncated, "done": terminated | truncated},
            batch_size=(b,), device=self.device)
