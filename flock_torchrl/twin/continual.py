"""Continual update: the policy in service learns from the flights the twin mirrors.

Every control step the twin's mirror holds the fleet's estimated state and the observation the
policy acted on. Consecutive steps make one transition per UAV that flew: the observation and
action at t, the reward of the task (the weights the policy was trained with) computed on the
estimated positions at t and t + 1, and the observation at t + 1. The transitions go into a
replay buffer; the algorithm of the policy's training run (critic, target networks and
optimizers restored from its checkpoint, the actor from the policy in service) takes
`updates_per_step` updates per control step once `warmup` transitions are in, and every
`push_every_steps` steps the updated actor's weights are copied into the policy in service.

With `background: true` the updates run in a thread beside the control loop, with the same
budget (`updates_per_step` credits per control step, a backlog of at most
`push_every_steps` steps' worth): the loop only adds transitions, hands out credits and, every
`push_every_steps` steps, loads the newest actor weights the thread has copied out. Nothing of
the learner runs inside the loop's step then, so a slow update cannot hold up the set-points.
"""

from __future__ import annotations

import argparse
import threading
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
from flock_torchrl.twin.config import reports_config_errors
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
    background: bool = False  # updates in a thread beside the control loop, not inside it

    def __post_init__(self) -> None:
        for name in ("updates_per_step", "batch_size", "buffer_size", "push_every_steps"):
            value = getattr(self, name)
            require(isinstance(value, int) and value >= 1,
                    f"twin.continual.{name}={value!r} must be an int >= 1")
        require(isinstance(self.warmup, int) and self.warmup >= 0,
                f"twin.continual.warmup={self.warmup!r} must be an int >= 0")
        require(isinstance(self.background, bool),
                f"twin.continual.background={self.background!r} must be true or false")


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
            train_cfg = train_config_from_hydra(saved["config"], run_inputs=False)
            state = saved["algorithm"]
        else:
            checkpoint = find_checkpoint(path)
            train_cfg = train_config_from_hydra(read_saved_config(checkpoint), run_inputs=False)
            state = None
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
        # background mode: credits for updates, the actor weights copied out for the next push
        self._lock = threading.Condition()
        self._credits = 0
        self._busy = False  # an update in progress
        self._push_requested = False
        self._snapshot: dict[str, torch.Tensor] | None = None
        self._stopping = False
        self._thread: threading.Thread | None = None

    def serve(self, served: torch.nn.Module) -> None:
        """Go on with another module in service (a new flight's): it gets the learner's actor."""
        if self.cfg.background:
            self.drain()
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
        count = flat.batch_size[0]  # not numel(): tensordict counts an empty batch as 1
        if count:
            with self._lock:
                self.buffer.extend(flat)
        return count

    def step(self) -> bool:
        """The updates of one control step; True when the served policy got new weights."""
        self.steps += 1
        if self.cfg.background:
            return self._step_beside()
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

    def _step_beside(self) -> bool:
        if self._thread is None:
            self._thread = threading.Thread(target=self._learn, name="continual-learner",
                                            daemon=True)
            self._thread.start()
        with self._lock:
            if len(self.buffer) >= max(self.cfg.warmup, 1):
                budget = self.cfg.updates_per_step * self.cfg.push_every_steps
                self._credits = min(self._credits + self.cfg.updates_per_step, budget)
            if self.steps % self.cfg.push_every_steps == 0:
                self._push_requested = True
            snapshot, self._snapshot = self._snapshot, None
            self._lock.notify()
        if snapshot is None:
            return False
        self.served.load_state_dict(snapshot)
        self.pushes += 1
        return True

    def _learn(self) -> None:
        """The background thread: one update per credit; the actor copied out on request."""
        while True:
            with self._lock:
                self._lock.wait_for(lambda: self._credits or self._stopping)
                if self._stopping:
                    return
                self._credits -= 1
                self._busy = True
                batch = self.buffer.sample()
            start = time.perf_counter()
            with torch.enable_grad():
                losses = self.algorithm.update(batch)
            self.update_seconds += time.perf_counter() - start
            self.updates += 1
            self.last_losses = {k: float(v) for k, v in losses.items()}
            with self._lock:
                self._busy = False
                if self._push_requested:
                    self._push_requested = False
                    self._snapshot = {k: v.detach().clone() for k, v in
                                      self.algorithm.policy.state_dict().items()}
                self._lock.notify_all()

    def drain(self, timeout_s: float = 60.0) -> bool:
        """Wait until the background thread has used its credits; False on timeout."""
        with self._lock:
            return self._lock.wait_for(lambda: not (self._credits or self._busy), timeout_s)

    def close(self) -> None:
        """Stop the background thread (after its update in progress)."""
        with self._lock:
            self._stopping = True
            self._lock.notify_all()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def summary(self) -> dict[str, Any]:
        return {"transitions": len(self.buffer), "updates": self.updates, "pushes": self.pushes,
                "background": self.cfg.background,
                "update_ms_mean": 1e3 * self.update_seconds / self.updates if self.updates
                else None, "last_losses": self.last_losses}



def save_learner_state(run: str | Path, out: str | Path) -> Path:
    """The algorithm state (networks, targets, optimizers) and config of a training run's
    checkpoint, without its replay buffer: a small file `continual.checkpoint` accepts."""
    checkpoint = find_checkpoint(run)
    config = read_saved_config(checkpoint)
    algorithm = build_algorithm(train_config_from_hydra(config, run_inputs=False))
    load_algorithm_state(algorithm, checkpoint)
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    torch.save({"config": config, "algorithm": algorithm.state_dict(), "source": str(checkpoint)},
               tmp)
    tmp.replace(out)
    return out


@reports_config_errors
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="save a training run's learner state (no "
                                     "replay buffer) for the twin's continual update")
    parser.add_argument("run", help="a training run folder or checkpoint")
    parser.add_argument("out", help="the .pt file to write")
    args = parser.parse_args(argv)
    print(save_learner_state(args.run, args.out))


if __name__ == "__main__":
    main()
