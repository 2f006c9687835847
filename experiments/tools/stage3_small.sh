#!/usr/bin/env bash
# The cheap proxy for stage-3 variants (issue 12): the curriculum on the
# learning tests' world (configs/small-3.toml: 3 agents, 10x10, lock-step so
# a seed repeats exactly), with every variant's stage 3 branching from the
# same stage-2 checkpoint of its seed; then each stage's network evaluated
# on the same fixed validation worlds, greedy and at epsilon 0.05.
#
#   experiments/tools/stage3_small.sh ROOT NAME SEED [--set KEY=VALUE ...]
#
# Stages 1-2 train once per seed into ROOT/base-sSEED (curriculum.last_stage
# = 2). The variant copies that folder to ROOT/NAME-sSEED and resumes it
# into stage 3 with the given stage-3 settings (a run before stage 3 takes
# them, see learner/src/run_dir.rs). A run already there is resumed. One
# line per (network, epsilon) goes to ROOT/results.csv:
# name,seed,network,epsilon,SR,MS,CA,on_goal (stage 1 and 2 under the name
# "base"; on_goal is the mean share of agents on their goals at the last
# step, experiments/tools/on_goal.py, graded where SR sits near 0).
# The validation worlds are made once in ROOT/val (`cpl-actor generate
# --size 10 --density 0.1 --agents 3 --count 200 --seed 31337`, a seed no
# actor uses). With BASE=NAME in the environment, variants branch from
# ROOT/NAME-sSEED instead, a base made elsewhere (say, one whose stage 2 was
# resumed to a longer budget). Needs the binaries on PATH.
#
# A variant whose settings keep it in stage 2 (`--set curriculum.last_stage=2
# --set curriculum.stage2_episodes=900`, later --set wins) is the control:
# its stage-2 network, trained on, is what gets evaluated.
#
# SETS="KEY=VALUE ..." adds settings to every run of ROOT, base and
# variants alike: another proxy world (env.agents=8), or a setting a run
# cannot change once begun (train.progress_reward). The validation worlds
# take SETS' env.agents (small-3's 3 without it). Keep one ROOT per SETS: the
# base and the worlds are made once.
set -euo pipefail
root=$1 name=$2 seed=$3
shift 3
sets=() agents=3
for kv in ${SETS:-}; do
    sets+=(--set "$kv")
    if [[ $kv == env.agents=* ]]; then agents=${kv#env.agents=}; fi
done
mkdir -p "$root"
if [ ! -d "$root/val" ]; then
    cpl-actor generate --size 10 --density 0.1 --agents "$agents" --count 200 --seed 31337 --out "$root/val"
fi
# eval NAME NET_FILE NET_LABEL: one results line per epsilon.
eval_net() {
    for eps in 0 0.05; do
        out="$(dirname "$2")/val-$3-$eps"
        cpl-actor eval --policy "checkpoint:$2" --instances "$root/val" --max-steps 64 \
            --epsilon "$eps" --out "$out" --overwrite --quiet
        # summary.csv: agents,density,instances,CA,CO,SR,MS,...
        share=$("$(dirname "$0")/on_goal.py" "$out" | cut -d, -f3)
        awk -F, -v n="$1" -v s="$seed" -v net="$3" -v e="$eps" -v g="$share" \
            'NR == 2 { print n "," s "," net "," e "," $6 "," $7 "," $4 "," g }' "$out/summary.csv" >> "$root/results.csv"
    done
}
base="$root/${BASE:-base}-s$seed"
if [ ! -e "$base/stage2.json" ]; then
    resume=()
    [ -e "$base/checkpoint.json" ] && resume=(--resume)
    cpl-learner train --config configs/small-3.toml --out "$base" --seed "$seed" "${resume[@]}" "${sets[@]}" \
        --set curriculum.last_stage=2
    eval_net base "$base/stage1.safetensors" stage1
    eval_net base "$base/stage2.safetensors" stage2
fi
run="$root/$name-s$seed"
[ -d "$run" ] || cp -r "$base" "$run"
cpl-learner train --config configs/small-3.toml --out "$run" --seed "$seed" --resume "${sets[@]}" \
    --set curriculum.last_stage=3 "$@"
if [ -e "$run/stage3.safetensors" ]; then
    eval_net "$name" "$run/stage3.safetensors" stage3
else
    eval_net "$name" "$run/stage2.safetensors" stage2
fi
