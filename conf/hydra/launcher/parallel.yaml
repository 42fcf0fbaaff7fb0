# Local parallel seeds with joblib: flock-train -m hydra/launcher=parallel seed=0,1
# Keep n_jobs at most the number of cores (threads=1 per run).
defaults:
  - joblib
n_jobs: 2
