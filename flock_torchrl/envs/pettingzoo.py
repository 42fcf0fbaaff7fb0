"""The flocking task as a PettingZoo `ParallelEnv`: one episode, agents `uav_0..uav_{N-1}`.

A thin view of a one-episode `FlockingEnv`, so the rules, rewards and layouts are exactly the
batched env's. A UAV leaves `agents` when it arrives or crashes (PettingZoo's convention), and
every UAV leaves at the step limit (truncation). Observations are the full observation s of
TASK_SPEC (`observation` of FlockingEnv), float32.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv

from flock_torchrl.dynamics import observation_sizes
from flock_torchrl.envs.flocking import FlockingEnv
from flock_torchrl.task import TaskConfig

STATUS_COLOURS = {0: "tab:blue", 1: "tab:green", 2: "tab:red"}


class FlockingParallelEnv(ParallelEnv):
    """PettingZoo view of the task (`render_mode="rgb_array"` draws the scene)."""

    metadata = {"name": "flocking_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, task: TaskConfig | None = None, render_mode: str | None = None,
                 render_size: int = 400, **task_overrides):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r} is not one of "
                             f"{self.metadata['render_modes']} or None")
        self._env = FlockingEnv(num_envs=1, task=task, **task_overrides)
        self.task = self._env.task
        self.render_mode, self.render_size = render_mode, render_size
        self.possible_agents = [f"uav_{i}" for i in range(self.task.n_agents)]
        self.agents: list[str] = []
        self._obs_size = observation_sizes(self.task)["observation"]
        self._td = None

    @functools.lru_cache(maxsize=None)  # noqa: B019 (PettingZoo expects the same object back)
    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-np.inf, np.inf, shape=(self._obs_size,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)  # noqa: B019
    def action_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._env.set_seed(seed)
        layout = (options or {}).get("layout")
        self._td = (self._env.reset(layout, set_state=True) if layout is not None
                    else self._env.reset())
        self.agents = list(self.possible_agents)
        return self._observations(), {a: {} for a in self.agents}

    def step(self, actions: dict[str, np.ndarray]):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        unknown = set(actions) - set(self.possible_agents)
        if unknown:
            raise ValueError(f"actions for unknown agents {sorted(unknown)}; agents are "
                             f"{self.possible_agents}")
        action = torch.zeros(1, self.task.n_agents, 2)
        for name, value in actions.items():  # agents that left may still be sent one: ignored
            action[0, self.possible_agents.index(name)] = torch.as_tensor(
                np.asarray(value, dtype=np.float32)).clamp(-1.0, 1.0)
        self._td.set(("agents", "action"), action)
        out = self._env.step(self._td)
        nxt = out.get("next")
        reward = nxt.get(("agents", "reward"))[0, :, 0]
        status = nxt.get(("agents", "status"))[0]
        truncated = bool(nxt.get("truncated")[0, 0])
        acting = list(self.agents)
        self._td = nxt
        rewards = {a: float(reward[self._index(a)]) for a in acting}
        terminations = {a: bool(status[self._index(a)] != 0) for a in acting}
        truncations = {a: truncated and not terminations[a] for a in acting}
        infos = {a: {"status": int(status[self._index(a)])} for a in acting}
        observations = self._observations(acting)
        self.agents = [a for a in acting if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode is None or self._td is None:
            return None
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        td, h = self._td, self.task.arena_half_size
        fig = Figure(figsize=(self.render_size / 100, self.render_size / 100), dpi=100)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes((0, 0, 1, 1))
        ax.set_xlim(-h, h)
        ax.set_ylim(-h, h)
        ax.set_aspect("equal")
        ax.axis("off")
        from matplotlib.patches import Circle

        for pos, radius in zip(td.get("obstacle_pos")[0].tolist(),
                               td.get("obstacle_radius")[0].tolist()):
            ax.add_patch(Circle(pos, radius, color="0.5"))
        ax.add_patch(Circle(td.get("target_pos")[0].tolist(), self.task.target_radius,
                            color="gold", alpha=0.5))
        pos = td.get(("agents", "pos"))[0]
        status = td.get(("agents", "status"))[0].tolist()
        ax.scatter(pos[:, 0], pos[:, 1], s=12, c=[STATUS_COLOURS[s] for s in status])
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self._td = None

    def state(self) -> np.ndarray:
        td = self._td
        return np.concatenate([td.get(("agents", "pos"))[0].flatten().numpy(),
                               td.get(("agents", "vel"))[0].flatten().numpy(),
                               td.get("target_pos")[0].numpy()]).astype(np.float32)

    def _index(self, agent: str) -> int:
        return self.possible_agents.index(agent)

    def _observations(self, agents: list[str] | None = None) -> dict[str, np.ndarray]:
        obs = self._td.get(("agents", "observation"))[0].numpy().astype(np.float32)
        return {a: obs[self._index(a)].copy() for a in (self.agents if agents is None else agents)}
