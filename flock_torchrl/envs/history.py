"""The window of past neighbour observations that BCDDPG's LSTM reads.

Two kinds of window, `[B, N, L, 5 K_obs]`, oldest step first, zero before the episode's first
step:

- `frames` (the paper's): s_c of each of the last L steps, every step's slots holding that
  step's nearest neighbours (torchrl's `CatFrames`);
- `tracks`: the K_obs neighbours of the present s_c, each slot followed back over the last L
  steps (u_j - u_i and v_j of the same UAV j at every step), so that the LSTM sees how each
  present neighbour moved. The last step equals the present s_c.
"""

from __future__ import annotations

from collections import deque

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import (CatFrames, Compose, EnvBase, Transform, TransformedEnv,
                          UnsqueezeTransform)

from flock_torchrl import dynamics as dyn
from flock_torchrl.task import TaskConfig

NEIGHBOUR_OBS = ("agents", "obs_neighbours")
NEIGHBOUR_HISTORY = ("agents", "neighbour_history")
HISTORY_KINDS = ("frames", "tracks")
_POS, _VEL, _STATUS = ("agents", "pos"), ("agents", "vel"), ("agents", "status")


def with_neighbour_history(env: EnvBase, length: int = 4, kind: str = "frames") -> TransformedEnv:
    """Add `("agents", "neighbour_history")` `[B, N, length, 5 K_obs]` of `kind` (module doc) to
    a `FlockingEnv` (`frames` works on any env with `("agents", "obs_neighbours")`)."""
    if not isinstance(length, int) or length < 1:
        raise ValueError(f"history_length={length!r} must be an int >= 1")
    if kind == "frames":
        return TransformedEnv(env, Compose(
            UnsqueezeTransform(dim=-2, in_keys=[NEIGHBOUR_OBS], out_keys=[NEIGHBOUR_HISTORY]),
            CatFrames(N=length, dim=-2, in_keys=[NEIGHBOUR_HISTORY], out_keys=[NEIGHBOUR_HISTORY],
                      padding="constant", padding_value=0.0, reset_key="_reset")))
    if kind == "tracks":
        return TransformedEnv(env, NeighbourTracks(env.task, env.batch_size[0], length,
                                                   env.device))
    raise ValueError(f"neighbour_history={kind!r} is not one of {HISTORY_KINDS}")


class NeighbourTracks(Transform):
    """The `tracks` window (module doc), from the true state every tensordict of `FlockingEnv`
    carries; the neighbours are chosen as the env chooses s_c's (`dynamics.select_neighbours`).

    The last `length` positions and velocities of every UAV are buffers, so the window is part
    of the transform's `state_dict` (checkpoints) and continues exactly after a resume.
    """

    def __init__(self, task: TaskConfig, num_envs: int, length: int,
                 device: torch.device | str = "cpu"):
        super().__init__(in_keys=[_POS, _VEL, _STATUS], out_keys=[NEIGHBOUR_HISTORY])
        self.task, self.length = task, length
        n = task.n_agents
        self.register_buffer("pos_frames", torch.zeros(num_envs, length, n, 2, device=device))
        self.register_buffer("vel_frames", torch.zeros(num_envs, length, n, 2, device=device))
        self.register_buffer("valid_frames",
                             torch.zeros(num_envs, length, dtype=torch.bool, device=device))

    def _push(self, tensordict: TensorDictBase, only: torch.Tensor | None = None) -> None:
        """Append the state in `tensordict` to the window of the episodes flagged in `only`
        (`[B]` bool; None: all)."""
        def shifted(frames, frame):
            return torch.cat((frames[:, 1:], frame.unsqueeze(1)), dim=1)

        pos, vel = tensordict.get(_POS), tensordict.get(_VEL)
        valid = torch.ones_like(self.valid_frames[:, 0])
        pushed = (shifted(self.pos_frames, pos), shifted(self.vel_frames, vel),
                  shifted(self.valid_frames, valid))
        if only is None:
            self.pos_frames, self.vel_frames, self.valid_frames = pushed
            return
        self.pos_frames = torch.where(only[:, None, None, None], pushed[0], self.pos_frames)
        self.vel_frames = torch.where(only[:, None, None, None], pushed[1], self.vel_frames)
        self.valid_frames = torch.where(only[:, None], pushed[2], self.valid_frames)

    def _window(self, tensordict: TensorDictBase) -> torch.Tensor:
        task = self.task
        pos, status = tensordict.get(_POS), tensordict.get(_STATUS)
        selected = dyn.select_neighbours(task, dyn.pairwise_distance(pos), status == dyn.FLYING)
        observed = dyn.first_neighbours(selected, task.k_observed_neighbours)
        steps = [dyn.neighbour_block(self.pos_frames[:, w], self.vel_frames[:, w],
                                     observed._replace(present=observed.present
                                                       & self.valid_frames[:, w, None, None]))
                 for w in range(self.length)]
        return torch.stack(steps, dim=-2)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        self._push(next_tensordict)
        next_tensordict.set(NEIGHBOUR_HISTORY, self._window(next_tensordict))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase | None,
               tensordict_reset: TensorDictBase) -> TensorDictBase:
        flags = None if tensordict is None else tensordict.get("_reset", None)
        started = (torch.ones_like(self.valid_frames[:, 0]) if flags is None
                   else flags.reshape(-1).to(torch.bool))
        self.valid_frames = self.valid_frames & ~started[:, None]
        self._push(tensordict_reset, only=started)
        tensordict_reset.set(NEIGHBOUR_HISTORY, self._window(tensordict_reset))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("NeighbourTracks builds its window while the env steps; it does not "
                           "apply to stored data")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        agents = observation_spec["agents"]
        b, n = agents.shape
        size = dyn.NEIGHBOUR_SLOT_SIZE * self.task.k_observed_neighbours
        agents[NEIGHBOUR_HISTORY[-1]] = Unbounded(shape=(b, n, self.length, size),
                                                  device=observation_spec.device)
        return observation_spec


class NeighbourWindow:
    """The window of `kind` built one step at a time outside a TorchRL env, from tensordicts
    `[B]` such as `FlockingEnv.reset(state, set_state=True, set_motion=True)` returns (the
    twin's mirror): `append(td)` sets `NEIGHBOUR_HISTORY` in `td`, as `with_neighbour_history`
    would at that step; `clear()` starts a new episode. `steps` counts the appends since then,
    `window` is the last window set."""

    def __init__(self, kind: str, length: int, task: TaskConfig, num_envs: int = 1):
        if kind not in HISTORY_KINDS:
            raise ValueError(f"neighbour_history={kind!r} is not one of {HISTORY_KINDS}")
        self.kind, self.length = kind, length
        self._frames: deque[torch.Tensor] = deque(maxlen=length)
        self._tracks = NeighbourTracks(task, num_envs, length) if kind == "tracks" else None
        self.steps = 0
        self.window: torch.Tensor | None = None

    def clear(self) -> None:
        self._frames.clear()
        self.steps, self.window = 0, None

    def append(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._tracks is not None:
            tensordict = (self._tracks._call(tensordict) if self.steps
                          else self._tracks._reset(None, tensordict))
        else:
            self._frames.append(tensordict.get(NEIGHBOUR_OBS))
            pad = [torch.zeros_like(self._frames[0])] * (self.length - len(self._frames))
            tensordict.set(NEIGHBOUR_HISTORY, torch.stack(pad + list(self._frames), dim=-2))
        self.steps += 1
        self.window = tensordict.get(NEIGHBOUR_HISTORY)
        return tensordict
