"""The flocking task of TASK_SPEC as a VMAS scenario, for `vmas.make_env(FlockingScenario(), ...)`.

The layouts, observations, statuses and rewards are FlockingEnv's own functions
(`envs/layout.py`, `dynamics.py`); the motion is VMAS's. Differences, all from VMAS's physics:
- A UAV is a VMAS agent with `DiffDrive` dynamics (forward speed, turn rate): the action's speed
  and turn map to those commands, then VMAS turns them into forces and integrates. The new
  velocity points along the heading at the start of the step (TASK_SPEC: the turned heading),
  and the heading turns by a_steer x theta_max during the step.
- The walls are VMAS's `x_semidim` / `y_semidim` clamps (FlockingEnv clips positions itself).
- Obstacles and the target are non-colliding landmarks drawn with the mean obstacle radius; the
  true, per-episode radii are the scenario's tensors and decide collisions (VMAS shapes cannot
  vary between parallel episodes). UAVs do not collide physically: collisions crash them (or
  are penalized, `crash_on_collision=False`), as in FlockingEnv.
- Arrived and crashed UAVs are commanded to stop; VMAS has no per-agent end of episode.

`fly_in_vmas` flies a FlockingEnv policy in the scenario on given layouts and returns the
state trajectory that `flock_torchrl.metrics.evaluate_metrics` reads: the sim-to-sim gap.
"""

from __future__ import annotations


import torch
from tensordict import TensorDict
from vmas.simulator.core import Agent, Landmark, Sphere, World
from vmas.simulator.dynamics.diff_drive import DiffDrive
from vmas.simulator.scenario import BaseScenario

from flock_torchrl import dynamics as dyn
from flock_torchrl.envs.layout import sample_layouts
from flock_torchrl.task import TaskConfig


class FlockingScenario(BaseScenario):
    """make_env kwargs: `task` (a `TaskConfig`, default TASK_SPEC's), `layout_seed` (int), and
    `layouts` (optional tensordict `[batch_dim]` of `rollout.layouts_td` to start from)."""

    def make_world(self, batch_dim: int, device: torch.device, **kwargs) -> World:
        task = kwargs.pop("task", None) or TaskConfig()
        self.task = task.replace(**kwargs.pop("task_overrides", {}))
        self.generator = torch.Generator(device=device).manual_seed(kwargs.pop("layout_seed", 0))
        self.given_layouts = kwargs.pop("layouts", None)
        if kwargs:
            raise ValueError(f"unknown FlockingScenario arguments {sorted(kwargs)}")
        if self.task.velocity_lag != 1 or self.task.command_delay_steps \
                or self.task.velocity_omega is not None:
            raise ValueError(f"velocity_lag={self.task.velocity_lag!r}, command_delay_steps="
                             f"{self.task.command_delay_steps!r}, velocity_omega="
                             f"{self.task.velocity_omega!r}: the VMAS scenario flies the task's "
                             "instant velocity response only (1.0, 0, null)")
        t, h = self.task, self.task.arena_half_size
        world = World(batch_dim, device, dt=t.dt, substeps=1, drag=0.0, linear_friction=0.0,
                      angular_friction=0.0, x_semidim=h, y_semidim=h)
        for i in range(t.n_agents):
            world.add_agent(Agent(name=f"uav_{i}", collide=False, rotatable=True,
                                  shape=Sphere(radius=t.uav_radius), u_range=1.0,
                                  dynamics=DiffDrive(world, integration="euler")))
        mean_radius = (t.obstacle_radius_min + t.obstacle_radius_max) / 2
        self.obstacles = [Landmark(name=f"obstacle_{m}", collide=False,
                                   shape=Sphere(radius=mean_radius))
                          for m in range(t.n_obstacles)]
        self.target = Landmark(name="target", collide=False, shape=Sphere(radius=t.target_radius))
        for landmark in [*self.obstacles, self.target]:
            world.add_landmark(landmark)
        b, n, m = batch_dim, t.n_agents, t.n_obstacles
        self.status = torch.zeros(b, n, dtype=torch.long, device=device)
        self.has_collided = torch.zeros(b, n, dtype=torch.bool, device=device)
        self.target_pos = torch.zeros(b, 2, device=device)
        self.obstacle_pos = torch.zeros(b, m, 2, device=device)
        self.obstacle_radius = torch.zeros(b, m, device=device)
        self.prev_pos = torch.zeros(b, n, 2, device=device)
        self.reward_now = torch.zeros(b, n, device=device)
        return world

    # ------------------------------------------------------------------ state
    def pos(self) -> torch.Tensor:
        return torch.stack([a.state.pos for a in self.world.agents], dim=1)

    def vel(self) -> torch.Tensor:
        return torch.stack([a.state.vel for a in self.world.agents], dim=1)

    def heading(self) -> torch.Tensor:
        return torch.stack([a.state.rot[:, 0] for a in self.world.agents], dim=1)

    def reset_world_at(self, env_index: int | None = None):
        device, t = self.world.device, self.task
        idx = (torch.arange(self.world.batch_dim, device=device) if env_index is None
               else torch.tensor([env_index], device=device))
        if self.given_layouts is not None:
            lay = self.given_layouts[idx]
            agent_pos, target_pos = lay.get(("agents", "pos")), lay.get("target_pos")
            obstacle_pos, obstacle_radius = lay.get("obstacle_pos"), lay.get("obstacle_radius")
        else:
            drawn = sample_layouts(t, idx.numel(), self.generator, device)
            agent_pos, target_pos = drawn.agent_pos, drawn.target_pos
            obstacle_pos, obstacle_radius = drawn.obstacle_pos, drawn.obstacle_radius
        self.target_pos[idx], self.obstacle_pos[idx] = target_pos, obstacle_pos
        self.obstacle_radius[idx] = obstacle_radius
        self.status[idx], self.has_collided[idx] = 0, False
        towards = target_pos - agent_pos.mean(-2)
        heading = torch.atan2(towards[:, 1], towards[:, 0])
        start_vel = t.v_max / 2 * torch.stack((heading.cos(), heading.sin()), dim=-1)
        for i, agent in enumerate(self.world.agents):
            for k, j in enumerate(idx.tolist()):
                agent.set_pos(agent_pos[k, i], batch_index=j)
                agent.set_rot(heading[k:k + 1], batch_index=j)
                agent.set_vel(start_vel[k], batch_index=j)
        for m, obstacle in enumerate(self.obstacles):
            for k, j in enumerate(idx.tolist()):
                obstacle.set_pos(obstacle_pos[k, m], batch_index=j)
        for k, j in enumerate(idx.tolist()):
            self.target.set_pos(target_pos[k], batch_index=j)
        self.reward_now[idx] = 0.0
        self._observe()

    # ------------------------------------------------------------------ step
    def process_action(self, agent: Agent):
        t, i = self.task, self.world.agents.index(agent)
        u = agent.action.u
        speed = t.v_min + (u[:, 0].clamp(-1, 1) + 1) / 2 * (t.v_max - t.v_min)
        turn_rate = u[:, 1].clamp(-1, 1) * t.theta_max / t.dt
        flying = self.status[:, i] == dyn.FLYING
        agent.action.u = torch.stack((torch.where(flying, speed, 0.0),
                                      torch.where(flying, turn_rate, 0.0)), dim=-1)

    def pre_step(self):
        self.prev_pos = self.pos().clone()
        self.active = self.status == dyn.FLYING

    def post_step(self):
        t = self.task
        pos = self.pos()
        uav_distance = dyn.pairwise_distance(pos)
        surface = dyn.obstacle_surface_distance(pos, self.obstacle_pos, self.obstacle_radius)
        collisions = dyn.detect_collisions(uav_distance, surface, self.active, t.d1, t.d3)
        self.status = dyn.update_status(self.status, pos, self.target_pos, t.target_radius,
                                        collisions, t.crash_on_collision)
        self.has_collided = self.has_collided | collisions.any
        selected = dyn.select_neighbours(t, uav_distance, self.status == dyn.FLYING)
        terms = dyn.step_reward_terms(t, self.prev_pos, pos, self.target_pos, collisions,
                                      selected, self.active)
        self.reward_now = sum(terms.values())
        self._observe()

    def _observe(self):
        t, pos = self.task, self.pos()
        flying = self.status == dyn.FLYING
        vel = torch.where(flying.unsqueeze(-1), self.vel(), 0.0)
        selected = dyn.nearest_flying(dyn.pairwise_distance(pos), flying,
                                      t.k_observed_neighbours)
        surface = dyn.obstacle_surface_distance(pos, self.obstacle_pos, self.obstacle_radius)
        self.blocks = dyn.observation_blocks(t, pos, vel, self.heading(), self.target_pos,
                                             self.obstacle_pos, self.obstacle_radius,
                                             dyn.first_neighbours(selected,
                                                                  t.k_observed_neighbours),
                                             surface)

    def observation(self, agent: Agent) -> torch.Tensor:
        return self.blocks["observation"][:, self.world.agents.index(agent)]

    def reward(self, agent: Agent) -> torch.Tensor:
        return self.reward_now[:, self.world.agents.index(agent)]

    def done(self) -> torch.Tensor:
        return ~(self.status == dyn.FLYING).any(-1)

    def info(self, agent: Agent) -> dict[str, torch.Tensor]:
        i = self.world.agents.index(agent)
        return {"status": self.status[:, i], "has_collided": self.has_collided[:, i]}

    def state_td(self) -> TensorDict:
        """The state contract of every episode now (the keys of `rollout.STATE_KEYS`)."""
        flying = (self.status == dyn.FLYING).unsqueeze(-1)
        b, n = self.status.shape
        agents = TensorDict({"pos": self.pos().clone(),
                             "vel": torch.where(flying, self.vel(), 0.0),
                             "heading": self.heading().clone(), "status": self.status.clone(),
                             "has_collided": self.has_collided.clone()}, batch_size=[b, n])
        return TensorDict({"agents": agents, "target_pos": self.target_pos.clone(),
                           "obstacle_pos": self.obstacle_pos.clone(),
                           "obstacle_radius": self.obstacle_radius.clone()}, batch_size=[b])


@torch.no_grad()
def fly_in_vmas(policy, task: TaskConfig, layouts: TensorDict, history_length: int = 4,
                device="cpu", neighbour_history: str = "frames") -> TensorDict:
    """Fly `policy` (a FlockingEnv policy) in the VMAS scenario from `layouts` `[E]`, for
    `task.max_steps` steps; returns the states `[E, T + 1]` like `rollout.fly_episodes`.
    The window is `frames` (envs/history.py); a `tracks` policy is refused."""
    if neighbour_history != "frames":
        raise ValueError(f"fly_in_vmas builds the frames window only; the policy reads "
                         f"neighbour_history={neighbour_history!r}")
    import vmas
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    episodes = layouts.shape[0]
    env = vmas.make_env(FlockingScenario(), num_envs=episodes, device=device,
                        continuous_actions=True, dict_spaces=False, task=task,
                        layouts=layouts.to(device))
    env.reset()
    scenario = env.scenario
    window = None
    states = [scenario.state_td()]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(task.max_steps):
            blocks = scenario.blocks
            s_c = blocks["obs_neighbours"].unsqueeze(-2)
            window = (torch.cat([torch.zeros_like(s_c)] * (history_length - 1) + [s_c], -2)
                      if window is None else torch.cat((window[..., 1:, :], s_c), -2))
            agents = TensorDict({**{k: v.clone() for k, v in blocks.items()},
                                 "neighbour_history": window.clone(),
                                 "status": scenario.status.clone()},
                                batch_size=[episodes, task.n_agents])
            action = policy(TensorDict({"agents": agents}, batch_size=[episodes])).get(
                ("agents", "action"))
            env.step([action[:, i] for i in range(task.n_agents)])
            states.append(scenario.state_td())
            if not (scenario.status == dyn.FLYING).any():
                break
    states.extend([states[-1]] * (task.max_steps + 1 - len(states)))
    return torch.stack(states, dim=1)


__all__ = ["FlockingScenario", "fly_in_vmas"]
