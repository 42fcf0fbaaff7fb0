#!/usr/bin/env bash
# BCDDPG and DDPG x seeds x flock sizes N = 6, 9, 12 (M = 6), each with the default budget;
# then each N's policies evaluated on the protocol (500 episodes, M = 5..10) at that N, beside
# the APF presets. Runs land in <out>/runs/<num>_<algo>_n<N>_seed<S>, evaluations in <out>/eval_n<N>.
#   launch/sweep_agents.sh [out_dir] [hydra overrides for every run ...]
# Knobs: SEEDS (0,1,2), ALGOS (bcddpg,ddpg), AGENTS (6,9,12), JOBS (2), EVAL (extra flock-eval
# overrides). Time on 2 cores: 18 runs x 40 min / JOBS, plus the evaluations.
set -euo pipefail
out=${1:-multirun/agents}
shift || true
agents=${AGENTS:-6,9,12}
jobs=("seed=${SEEDS:-0,1,2}" "algo=${ALGOS:-bcddpg,ddpg}" "env.n_agents=${agents}"
      experiment.final_eval=false "hydra.sweep.dir=${out}/runs" "$@")
# every job's settings first, so that a bad one stops the sweep before any job trains
flock-train -m "${jobs[@]}" check_only=true "hydra.sweep.dir=$(mktemp -d)" > /dev/null
for n in ${agents//,/ }; do  # and the evaluations' settings (EVAL), with a preset in place of the policies
  # shellcheck disable=SC2086
  flock-eval "policies=[apf_tight]" "n_agents=${n}" ${EVAL:-} check_only=true \
    "hydra.run.dir=$(mktemp -d)" > /dev/null
done
flock-train -m hydra/launcher=parallel "hydra.launcher.n_jobs=${JOBS:-2}" "${jobs[@]}"
for n in ${agents//,/ }; do
  policies=$(ls -d "${out}"/runs/*_n"${n}"_seed*/ | sed 's:/$::' | paste -sd, -)
  # shellcheck disable=SC2086
  flock-eval "policies=[${policies},apf_tight,apf_spread]" "n_agents=${n}" \
    "hydra.run.dir=${out}/eval_n${n}" ${EVAL:-}
done
