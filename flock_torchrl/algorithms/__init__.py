"""Algorithm plug-ins of the training loop (see `common.Algorithm`)."""

from flock_torchrl.algorithms.common import (Algorithm, AlgorithmConfigError, EnvInfo,
                                             TrainingHyperparameters, build_config,
                                             flatten_active_agents)
from flock_torchrl.algorithms.ddpg import DDPG, DDPGConfig
from flock_torchrl.algorithms.maddpg import MADDPG
from flock_torchrl.algorithms.ppo import PPO, PPOConfig
from flock_torchrl.algorithms.td3 import TD3, TD3Config

__all__ = ["DDPG", "MADDPG", "PPO", "TD3", "Algorithm", "AlgorithmConfigError", "DDPGConfig",
           "EnvInfo", "PPOConfig", "TD3Config", "TrainingHyperparameters", "build_config", "flatten_active_agents"]
