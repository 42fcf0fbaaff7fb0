"""MADDPG: decentralized actors (BCDDPG or MLP, shared by the UAVs), a centralized critic.

The critic of UAV i sees every UAV's observation and action (`models/central.py`); the actors
still act on their own observations only, so execution stays decentralized. Transitions are
stored per step with the agent dimension kept (`[K, N]`); the losses (torchrl `DDPGLoss`) are
averaged over the UAVs flying at the start of the step (`loss_mask_key`).
"""

from __future__ import annotations

from tensordict import TensorDictBase

from flock_torchrl.algorithms.common import scale_reward
from flock_torchrl.algorithms.ddpg import DDPG, DDPGConfig
from flock_torchrl.models import NetworkConfig
from flock_torchrl.models.central import make_central_critic

ACTIVE = ("agents", "active")


class MADDPG(DDPG):
    """DDPG with a centralized critic; settings as `DDPGConfig` (conf/algo/maddpg.yaml)."""

    config_class = DDPGConfig

    def _make_critic(self, sizes: dict[str, int], net: NetworkConfig, task):
        return make_central_critic(sizes, net, self.env_info.n_agents, task, self.action_dim)

    def _make_loss(self, actor, critic):
        loss, critic_params = super()._make_loss(actor, critic)
        loss.loss_mask_key = ACTIVE
        return loss, critic_params

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        steps = batch.reshape(-1)
        status = steps.get(("agents", "status"))
        steps = steps[(status == 0).any(-1)]
        keys = self._observation_keys + ["status"]
        agents = steps.get("agents").select(*keys, "action")
        agents.set("active", agents.get("status") == 0)
        out = steps.empty()
        out.set("agents", agents)
        out.set(("next", "agents"), steps.get(("next", "agents")).select(
            *keys, "reward", "done", "terminated"))
        return scale_reward(out, self.config.reward_scale)
