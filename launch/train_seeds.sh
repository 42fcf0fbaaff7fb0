#!/usr/bin/env bash
# BCDDPG and DDPG, three seeds each, on the default task (N = 6, M = 6), one after the other,
# each with the default 40-minute budget; then one evaluation of all six policies against the APF
# presets on the protocol (500 episodes, M = 5..10). Runs land in multirun/train/<date>/.
# A run cut short (session end, SIGTERM) resumes with: flock-train resume=<its folder>
# Usage: launch/train_seeds.sh [sweep_dir] [hydra overrides for every run ...]
set -euo pipefail
sweep_dir=${1:-multirun/train/seeds}
shift || true
flock-train -m seed=0,1,2 algo=bcddpg,ddpg "$@" check_only=true "hydra.sweep.dir=$(mktemp -d)" \
  > /dev/null  # every job's settings, before any trains
flock-train -m seed=0,1,2 algo=bcddpg,ddpg experiment.final_eval=false "hydra.sweep.dir=${sweep_dir}" "$@"
policies=$(ls -d "${sweep_dir}"/*/ | sed 's:/$::' | paste -sd, -)
flock-eval "policies=[${policies},apf_tight,apf_spread]" "hydra.run.dir=${sweep_dir}/eval"
