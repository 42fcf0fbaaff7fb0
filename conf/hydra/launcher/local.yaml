# The same jobs as slurm.yaml on this machine, each in its own process (submitit's local executor):
# flock-train -m hydra/launcher=local seed=0,1
defaults:
  - submitit_local
timeout_min: 60
cpus_per_task: 1
gpus_per_node: 0
