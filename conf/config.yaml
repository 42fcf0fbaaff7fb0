# flock-train: train a flocking policy (docs/training.md). Schema and checks: flock_torchrl/config.py.
defaults:
  - env: flocking  # the training task
  - algo: bcddpg  # bcddpg | ddpg | a user's algorithm (its _target_ class)
  - experiment: default  # default | quick | r200 | paper | ppo | m8_averaged | m6_penalty | m6_margin | m6_margin_rule | m6_averaged_margin_rule
  - logger: csv  # csv | tensorboard | wandb
  # the tuned settings of ${experiment} for this algo and env, where conf/recipe has them
  # (experiment=default or quick with algo=bcddpg or ddpg on env=flocking; r200: none)
  - optional recipe: ${experiment}_${algo}_${env}
  - _self_

seed: 0  # seeds torch and the env's layouts; must stay below 1000000 (evaluation seeds)
device: cpu  # torch device of env, networks and buffer
threads: 1  # torch CPU threads (1 is fastest on small shared machines)
resume: null  # a run folder or checkpoint folder to continue exactly where it stopped
init_from: null  # a run folder or checkpoint: a new run starting from its networks and optimizer moments, with this run's learning rates and noise (fine-tuning)
ddpg_checkpoint: null  # a DDPG run folder to add to the final evaluation
check_only: false  # true: check the settings (of every job, with -m) and exit without training

hydra:
  run:
    # a resume's own record goes inside the run it continues: <run>/resumes/<time>
    dir: ${resume_record_dir:${resume},outputs/train/${algo.name}/${now:%Y-%m-%d_%H-%M-%S}_seed${seed}}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${algo.name}_n${env.n_agents}_seed${seed}
  job:
    chdir: false
