# flock-eval: fly policies on the evaluation layouts and write metrics.json, report.md, figures
# and the measured trajectories into the run folder. Schema and checks: flock_torchrl/evaluate.py.

# Policies to compare, each one of:
#   a registered name (greedy, random, apf_tight, apf_spread, olfati_saber),
#   "package.module:factory" (a callable taking the TaskConfig and returning a TensorDictModule),
#   a path to a training checkpoint, policy.pt or run folder;
#   any of these as 'LABEL=SPEC' (quoted), to name it LABEL in the results.
policies: [greedy, random, apf_tight, apf_spread, olfati_saber]
n_obstacles: [5, 6, 7, 8, 9, 10]  # the obstacle counts M to test (paper: 5..10)
episodes: 500  # episodes per policy and M (paper: 500)
n_agents: 6  # N
seed: 1000000  # layout seed base; training seeds stay below 1000000, so layouts are disjoint
batch_size: 500  # episodes flown at once
device: cpu  # torch device for env and policies
threads: 1  # torch CPU threads (1 is fastest on small shared machines)
task: {}  # any other TaskConfig field, e.g. {crash_on_collision: true, v_min: 0.05}
scene_obstacles: 8  # the fixed scene drawn for every policy (paper Fig. 7)
scene_seed: 7  # layout seed of that scene (offset from `seed`)
save_trajectories: true  # write trajectories/<policy>/M<m> as TensorDict memmaps
check_only: false  # true: check the settings, load each policy, and exit without flying

hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/eval/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
