#!/usr/bin/env bash
# BCDDPG x seeds trained at each obstacle count M = 5..10 (N = 6), each with the default budget;
# then every policy on the protocol (500 episodes, M = 5..10): how the training M carries over
# to the others. Runs land in <out>/runs/<num>_<algo>_m<M>_seed<S>, the evaluation in <out>/eval.
#   launch/sweep_obstacles.sh [out_dir] [hydra overrides for every run ...]
# Knobs: SEEDS (0,1,2), ALGOS (bcddpg), OBSTACLES (5,6,7,8,9,10), JOBS (2), EVAL (extra
# flock-eval overrides). Time on 2 cores: 18 runs x 40 min / JOBS, plus the evaluation.
set -euo pipefail
out=${1:-multirun/obstacles}
shift || true
jobs=("seed=${SEEDS:-0,1,2}" "algo=${ALGOS:-bcddpg}" "env.n_obstacles=${OBSTACLES:-5,6,7,8,9,10}"
      experiment.final_eval=false "hydra.sweep.dir=${out}/runs"
      'hydra.sweep.subdir=${hydra.job.num}_${algo.name}_m${env.n_obstacles}_seed${seed}' "$@")
# every job's settings first, so that a bad one stops the sweep before any job trains
flock-train -m "${jobs[@]}" check_only=true "hydra.sweep.dir=$(mktemp -d)" > /dev/null
# shellcheck disable=SC2086
flock-eval "policies=[apf_tight]" ${EVAL:-} check_only=true "hydra.run.dir=$(mktemp -d)" \
  > /dev/null  # and the evaluation's settings (EVAL), with a preset in place of the policies
flock-train -m hydra/launcher=parallel "hydra.launcher.n_jobs=${JOBS:-2}" "${jobs[@]}"
policies=$(ls -d "${out}"/runs/*_m*_seed*/ | sed 's:/$::' | paste -sd, -)
# shellcheck disable=SC2086
flock-eval "policies=[${policies},apf_tight,apf_spread]" "hydra.run.dir=${out}/eval" ${EVAL:-}
