#!/usr/bin/env bash
# Every algorithm x seeds on the default task (N = 6, M = 6), each with the same settings, those
# of experiment=r200 (the default experiment without the BCDDPG and DDPG recipe of conf/recipe:
# 2M frames, stopped at 40 minutes of wall time), JOBS runs at a time; then one protocol
# evaluation (500 episodes, M = 5..10, crashes on) of every trained policy beside the APF
# presets: the algorithms table of docs/algorithms.md.
#   launch/algos_table.sh [out_dir] [hydra overrides for every run ...]
# Knobs: SEEDS (0,1,2), OFF_POLICY (bcddpg,ddpg,td3,maddpg), ON_POLICY (ippo,mappo; they train
# with experiment=ppo), JOBS (2), EVAL ("" : extra flock-eval overrides). An experiment=... among
# the overrides replaces r200 for the off-policy runs.
set -euo pipefail
out=${1:-multirun/algos}
shift || true
seeds=${SEEDS:-0,1,2}
launch=(-m hydra/launcher=parallel "hydra.launcher.n_jobs=${JOBS:-2}" "seed=${seeds}"
        experiment.final_eval=false)
# every job's settings first, so that a bad one stops the sweeps before any job trains
if [[ -n ${OFF_POLICY-bcddpg,ddpg,td3,maddpg} ]]; then
  flock-train -m "seed=${seeds}" "algo=${OFF_POLICY-bcddpg,ddpg,td3,maddpg}" experiment=r200 "$@" \
    check_only=true "hydra.sweep.dir=$(mktemp -d)" > /dev/null
fi
if [[ -n ${ON_POLICY-ippo,mappo} ]]; then
  flock-train -m "seed=${seeds}" "algo=${ON_POLICY-ippo,mappo}" experiment=ppo "$@" \
    check_only=true "hydra.sweep.dir=$(mktemp -d)" > /dev/null
fi
# shellcheck disable=SC2086
flock-eval "policies=[apf_tight]" ${EVAL:-} check_only=true "hydra.run.dir=$(mktemp -d)" \
  > /dev/null  # and the evaluation's settings (EVAL), with a preset in place of the policies
if [[ -n ${OFF_POLICY-bcddpg,ddpg,td3,maddpg} ]]; then
  flock-train "${launch[@]}" "algo=${OFF_POLICY-bcddpg,ddpg,td3,maddpg}" experiment=r200 \
    "hydra.sweep.dir=${out}/off_policy" "$@"
fi
if [[ -n ${ON_POLICY-ippo,mappo} ]]; then
  flock-train "${launch[@]}" "algo=${ON_POLICY-ippo,mappo}" experiment=ppo \
    "hydra.sweep.dir=${out}/on_policy" "$@"
fi
policies=$(ls -d "${out}"/*_policy/*/ | grep -v '/\.' | sed 's:/$::' | paste -sd, -)
# shellcheck disable=SC2086
flock-eval "policies=[${policies},apf_tight,apf_spread]" "hydra.run.dir=${out}/eval" ${EVAL:-}
