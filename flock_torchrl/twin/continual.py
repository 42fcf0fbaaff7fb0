"""Continual update: the policy in service learns from the flights the twin mirrors.

Every control step the twin's mirror holds the fleet's estimated state and the observation the
policy acted on. Consecutive steps make one transition per UAV that flew: the observation and
action at t, the reward of the task (the weights the policy was trained with) computed on the
estimated positions at t and t + 1, and the observation at t + 1. The transitions go into a
replay buffer; the algorithm of the policy's training run (critic, target networks and
optimizers restored from its checkpoint, the actor from the policy in service) takes
`updates_per_step` updates per control step once `warmup` transitions are in, and every
`push_every_steps` steps the updated actor's weights are copied into the policy in service.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from flock_torchrl import dynamics as dyn
from flock_torchrl.checkpoint import (
    LOAD_KWARGS,
    build_algorithm,
    find_checkpoint,
    load_algorithm_state,
    read_saved_config,
)
from flock_torchrl.config import train_config_from_hydra
from flock_torchrl.task import TaskConfig
from flock_torchrl.twin.scale import TwinConfigError, require


@dataclass
class ContinualConfig:
    checkpoint: str | None = None  # the served policy's training run, checkpoint or learner
    # state file (save_learner_state; null: off)
    updates_per_step: int = 1  # optimizer updates per control step
    batch_size: int = 256  # agent transitions per update
    buffer_size: int = 100000
    warmup: int = 300  # agent transitions before the first update
    push_every_steps: int = 20  # control steps between weight pushes to the policy in service

    def __post_init__(self) -> None:
        for name in ("updates_per_step", "batch_size", "buffer_size", "push_every_steps"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1,
                    f"twin.continual.{name}={value!r} must be an int >= 1")
        require(isinstance(self.warmup, int) and self.warmup >= 0,
                f"twin.continual.warmup={self.warmup!r} must be an int >= 0")


def flown_reward(task: TaskConfig, state: TensorDictBase, next_state: TensorDictBase
                 ) -> torch.Tensor:
    """The task's reward `[B, N, 1]` of the step from `state` to `next_state` (mirror states
    with STATE_KEYS), as FlockingEnv computes it, on the estimated positions."""
    prev_pos, pos = state["agents", "pos"], next_state["agents", "pos"]
    active = state["agents", "status"] == dyn.FLYING
    uav_distance = dyn.pairwise_distance(pos)
    surface = dyn.obstacle_surface_distance(pos, next_state["obstacle_pos"],
                                            next_state["obstacle_radius"])
    collisions = dyn.detect_collisions(uav_distance, surface, active, task.d1, task.d3)
    selected = dyn.select_neighbours(task, uav_distance,
                                     next_state["agents", "status"] == dyn.FLYING)
    terms = dyn.step_reward_terms(task, prev_pos, pos, next_state["target_pos"], collisions,
                                  selected, active)
    return sum(terms.values()).unsqueeze(-1)


class ContinualLearner:
    """Fine-tunes `served` (the policy module in service) on flown transitions."""

    def __init__(self, cfg: ContinualConfig, served: torch.nn.Module, task: TaskConfig):
        path = Path(cfg.checkpoint).expanduser()
        if path.is_file():  # a learner state file (save_learner_state)
            saved = torch.load(path, map_location="cpu", **LOAD_KWARGS)
            train_cfg, state = train_config_from_hydra(saved["config"]), saved["algorithm"]
        else:
            checkpoint = find_checkpoint(path)
            train_cfg, state = train_config_from_hydra(read_saved_config(checkpoint)), None
        if train_cfg.env.kind != "flocking":
            raise TwinConfigError(f"twin.continual.checkpoint={cfg.checkpoint!r} was trained on "
                                  f"env.kind={train_cfg.env.kind!r}; the twin mirrors the "
                                  f"flocking task")
        self.cfg, self.served = cfg, served
        self.algorithm = build_algorithm(train_cfg)
        if self.algorithm.on_policy:
            raise TwinConfigError(f"twin.continual.checkpoint={cfg.checkpoint!r}: "
                                  f"{train_cfg.algo_name} is on-policy; continual update needs "
                                  f"an off-policy algorithm (bcddpg, ddpg, td3, maddpg)")
        if state is None:
            load_algorithm_state(self.algorithm, checkpoint)
        else:
            self.algorithm.load_state_dict(state)
        try:
            self.algorithm.policy.load_state_dict(served.state_dict())
        except RuntimeError as error:
            raise TwinConfigError(f"twin.continual.checkpoint={cfg.checkpoint!r} does not train "
                                  f"the served policy's network: {error}") from error
        # rewards as in the policy's training; the motion and geometry of the twin's task
        self.reward_task = task.replace(rewards=train_cfg.env.task_config().rewards)
        self.buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(cfg.buffer_size),
                                             batch_size=cfg.batch_size)
        self.steps = self.updates = self.pushes = 0
        self.update_seconds = 0.0
        self.last_losses: dict[str, float] = {}

    def serve(self, served: torch.nn.Module) -> None:
        """Go on with another module in service (a new flight's): it gets the learner's actor."""
        self.served = served
        served.load_state_dict(self.algorithm.policy.state_dict())

    def add(self, obs: TensorDictBase, action: torch.Tensor, state: TensorDictBase,
            next_obs: TensorDictBase, next_state: TensorDictBase, used: torch.Tensor) -> int:
        """One step's transitions of the UAVs in `used` `[B, N]` (`obs` with its neighbour
        window, as the policy saw it); returns how many UAV transitions it added."""
        batch = obs.clone()
        batch.set(("agents", "action"), action)
        # process_batch keeps the UAVs flying at the start of the step: the others are not
        status = batch.get(("agents", "status"))
        batch.set(("agents", "status"), torch.where(used, status, dyn.ARRIVED))
        nxt = next_obs.select("agents").clone()
        nxt.set(("agents", "reward"), flown_reward(self.reward_task, state, next_state))
        batch.set("next", nxt)
        flat = self.algorithm.process_batch(batch)
        if flat.numel():
            self.buffer.extend(flat)
        return flat.numel()

    def step(self) -> bool:
        """The updates of one control step; True when the served policy got new weights."""
        self.steps += 1
        if len(self.buffer) >= max(self.cfg.warmup, 1):
            start = time.perf_counter()
            for _ in range(self.cfg.updates_per_step):
                losses = self.algorithm.update(self.buffer.sample())
                self.updates += 1
            self.last_losses = {k: float(v) for k, v in losses.items()}
            self.update_seconds += time.perf_counter() - start
        if self.updates and self.steps % self.cfg.push_every_steps == 0:
            self.served.load_state_dict(self.algorithm.policy.state_dict())
            self.pushes += 1
            return True
        return False

    def summary(self) -> dict[str, Any]:
        return {"transitions": len(self.buffer), "updates": self.updates, "pushes": self.pushes,
                "update_ms_mean": 1e3 * self.update_seconds / self.updates if self.updates
                else None, "last_losses": self.last_losses}



def save_learner_state(run: str | Path, out: str | Path) -> Path:
    """The algorithm state (networks, targets, optimizers) and config of a training run's
    checkpoint, without its replay buffer: a small file `continual.checkpoint` accepts."""
    checkpoint = find_checkpoint(run)
    config = read_saved_config(checkpoint)
    algorithm = build_algorithm(train_config_from_hydra(config))
    load_algorithm_state(algorithm, checkpoint)
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"config": config, "algorithm": algorithm.state_dict(), "source": str(checkpoint)},
               tmp)
    tmp.replace(out)
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="save a training run's learner state (no "
                                     "replay buffer) for the twin's continual update")
    parser.add_argument("run", help="a training run folder or checkpoint")
    parser.add_argument("out", help="the .pt file to write")
    args = parser.parse_args(argv)
    print(save_learner_state(args.run, args.out))


if __name__ == "__main__":
    main()
