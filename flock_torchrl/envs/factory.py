"""The training environment of `env.kind`: the flocking task natively, through PettingZoo, or a
VMAS scenario, each seen by the loop and the algorithms through the same keys.

Foreign environments get `AgentStatus`: `("agents", "status")` (0: acting, 1: done; the
flocking task's 0/1/2 in spirit) and agent-level `done` / `terminated`, which `DDPGLoss` and the
replay-buffer code read, so the algorithms need not know which environment they train on.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase, SerialEnv, Transform, TransformedEnv

from flock_torchrl.task import TaskConfig

KINDS = ("flocking", "pettingzoo", "vmas")
STATUS = ("agents", "status")


class AgentStatus(Transform):
    """Writes `("agents", "status")` and, where the env has none, agent-level done flags.

    A UAV (agent) is acting while its mask (`("agents", "mask")`, PettingZoo) is set and its
    agent-level done is not; VMAS envs, which have neither, keep every agent acting until the
    episode's root done.
    """

    def __init__(self, n_agents: int, has_mask: bool, has_agent_done: bool):
        super().__init__(in_keys=[], out_keys=[STATUS])
        self.n_agents, self.has_mask, self.has_agent_done = n_agents, has_mask, has_agent_done

    def _status(self, td: TensorDictBase, after_step: bool) -> torch.Tensor:
        shape = (*td.batch_size, self.n_agents)
        acting = torch.ones(shape, dtype=torch.bool, device=td.device)
        if self.has_mask:
            acting &= td.get(("agents", "mask")).reshape(shape)
        if after_step:
            acting &= ~td.get(("agents", "done")).reshape(shape)
        return (~acting).long()

    def _agent_done_from_root(self, td: TensorDictBase) -> None:
        if not self.has_agent_done:
            for flag in ("done", "terminated"):
                root = td.get(flag)
                td.set(("agents", flag),
                       root.unsqueeze(-2).expand(*root.shape[:-1], self.n_agents, 1).clone())

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        self._agent_done_from_root(next_tensordict)
        next_tensordict.set(STATUS, self._status(next_tensordict, after_step=True))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        self._agent_done_from_root(tensordict_reset)
        tensordict_reset.set(STATUS, self._status(tensordict_reset, after_step=False))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        agents = observation_spec["agents"]
        agents[STATUS[-1]] = Categorical(3, shape=agents.shape, dtype=torch.long,
                                         device=observation_spec.device)
        return observation_spec

    def transform_done_spec(self, done_spec: Composite) -> Composite:
        if not self.has_agent_done:
            shape = (*done_spec.shape, self.n_agents)
            agents = Composite(shape=shape, device=done_spec.device)
            for flag in ("done", "terminated"):
                agents[flag] = Categorical(2, shape=(*shape, 1), dtype=torch.bool,
                                           device=done_spec.device)
            done_spec["agents"] = agents
        return done_spec


def pettingzoo_env(task: TaskConfig, num_envs: int, seed: int, device) -> EnvBase:
    """`num_envs` copies of `FlockingParallelEnv` under torchrl's `PettingZooWrapper`, batched by
    `SerialEnv`, with `AgentStatus`."""
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    from flock_torchrl.envs.pettingzoo import FlockingParallelEnv

    names = [f"uav_{i}" for i in range(task.n_agents)]

    def make():
        return PettingZooWrapper(FlockingParallelEnv(task=task), use_mask=True,
                                 group_map={"agents": names}, categorical_actions=False,
                                 done_on_any=False, device=device)

    env = SerialEnv(num_envs, make, device=device)
    env.set_seed(seed)
    return TransformedEnv(env, AgentStatus(task.n_agents, has_mask=True, has_agent_done=True))


def vmas_env(scenario: str, n_agents: int, num_envs: int, max_steps: int, seed: int, device,
             scenario_kwargs: dict | None = None) -> EnvBase:
    """torchrl's `VmasEnv` of `scenario` (continuous actions), with `AgentStatus`."""
    from torchrl.envs.libs.vmas import VmasEnv

    env = VmasEnv(scenario, num_envs=num_envs, n_agents=n_agents, max_steps=max_steps,
                  continuous_actions=True, seed=seed, device=device, **(scenario_kwargs or {}))
    groups = list(env.group_map)
    if groups != ["agents"]:
        raise ValueError(f"VMAS scenario {scenario!r} has agent groups {groups}; the loop "
                         f"trains one group named 'agents'")
    space = env.full_action_spec["agents", "action"].space
    if not (torch.all(space.low == -1) and torch.all(space.high == 1)):
        raise ValueError(f"VMAS scenario {scenario!r} has actions in [{space.low.min()}, "
                         f"{space.high.max()}]; the actors act in [-1, 1]")
    return TransformedEnv(env, AgentStatus(n_agents, has_mask=False, has_agent_done=False))


def make_training_env(env_cfg, task: TaskConfig, seed: int, device,
                      num_envs: int | None = None) -> EnvBase:
    """The env `flock-train` collects from, for `env_cfg.kind` (`config.EnvConfig`)."""
    num_envs = env_cfg.num_envs if num_envs is None else num_envs
    if env_cfg.kind == "flocking":
        from flock_torchrl.envs.flocking import FlockingEnv
        from flock_torchrl.envs.history import with_neighbour_history

        return with_neighbour_history(FlockingEnv(num_envs=num_envs, seed=seed, device=device,
                                                  task=task), env_cfg.history_length,
                                      env_cfg.neighbour_history)
    if env_cfg.kind == "pettingzoo":
        return pettingzoo_env(task, num_envs, seed, device)
    if env_cfg.kind == "vmas":
        return vmas_env(env_cfg.scenario, env_cfg.n_agents, num_envs, env_cfg.max_steps, seed,
                        device, env_cfg.scenario_kwargs)
    raise ValueError(f"env.kind={env_cfg.kind!r} is not one of {KINDS}")


def env_info_for(cfg, env: EnvBase | None = None):
    """The `EnvInfo` of `cfg`'s training env (built with one episode when `env` is None)."""
    from flock_torchrl.algorithms.common import EnvInfo

    task = cfg.env.task_config()
    env = env if env is not None else make_training_env(cfg.env, task, 0, "cpu", num_envs=1)
    return EnvInfo(observation_sizes_of(env, cfg.env.kind, task), env.full_action_spec,
                   cfg.env.n_agents, cfg.env.history_length,
                   None if cfg.env.kind == "vmas" else task, cfg.env.kind)


def observation_sizes_of(env: EnvBase, kind: str, task: TaskConfig) -> dict[str, int]:
    """Feature sizes of the observation keys the algorithms read."""
    if kind == "flocking":
        from flock_torchrl.dynamics import observation_sizes

        return observation_sizes(task)
    return {"observation": env.observation_spec["agents", "observation"].shape[-1]}
