# Slurm through submitit: flock-train -m hydra/launcher=slurm hydra.launcher.partition=<p> seed=0,1,2
# Every key of hydra-submitit-launcher's submitit_slurm applies; these are the project's defaults.
defaults:
  - submitit_slurm
timeout_min: 60  # a default-experiment run trains for at most 40 minutes, plus its final evaluation
cpus_per_task: 2  # one torch thread per run (threads=1) plus the collector's env stepping
gpus_per_node: 0  # the default experiment runs on CPU; set with device=cuda
mem_gb: 8
tasks_per_node: 1
nodes: 1
