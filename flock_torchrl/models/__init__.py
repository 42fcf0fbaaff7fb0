"""Actor and critic networks: BCDDPG's behaviour-coupling actor, the DDPG MLP actor, the critic."""

from flock_torchrl.models.bcddpg import (NetworkConfig, WindowLSTM, make_bcddpg_actor, make_critic,
                                         make_mlp_actor, make_value)

__all__ = ["NetworkConfig", "WindowLSTM", "make_bcddpg_actor", "make_critic", "make_mlp_actor",
           "make_value"]
