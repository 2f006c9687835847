#!/usr/bin/env bash
# The cheap proxy for stage-3 variants (issue 12): the whole curriculum on
# the learning tests' world (configs/small-3.toml: 3 agents, 10x10, lock-step
# so a seed repeats exactly), then the run's network at the end of each
# stage evaluated on the same fixed validation worlds, greedy and at
# epsilon 0.05.
#
#   tools/experiments/stage3_small.sh ROOT NAME SEED [--set KEY=VALUE ...]
#
# Trains into ROOT/NAME-sSEED (resuming it if it is there) and appends one
# line per (network, epsilon) to ROOT/results.csv:
# name,seed,network,epsilon,SR,MS,CA. The validation worlds are made once
# in ROOT/val (`cpl-actor generate --size 10 --density 0.1 --agents 3
# --count 200 --seed 31337`, a seed no actor uses). Variants that only
# change stage 3 share stages 1-2 exactly with the same seed. Needs the
# release binaries on PATH.
set -euo pipefail
root=$1 name=$2 seed=$3
shift 3
run="$root/$name-s$seed"
mkdir -p "$root"
if [ ! -d "$root/val" ]; then
    cpl-actor generate --size 10 --density 0.1 --agents 3 --count 200 --seed 31337 --out "$root/val"
fi
resume=()
[ -e "$run/checkpoint.json" ] && resume=(--resume)
cpl-learner train --config configs/small-3.toml --out "$run" --seed "$seed" "${resume[@]}" "$@"
for net in stage1 stage2 stage3; do
    for eps in 0 0.05; do
        out="$run/val-$net-$eps"
        cpl-actor eval --policy "checkpoint:$run/$net.safetensors" --instances "$root/val" --max-steps 64 \
            --epsilon "$eps" --out "$out" --overwrite --quiet
        # summary.csv: agents,density,instances,CA,CO,SR,MS,...
        awk -F, -v n="$name" -v s="$seed" -v net="$net" -v e="$eps" \
            'NR == 2 { print n "," s "," net "," e "," $6 "," $7 "," $4 }' "$out/summary.csv" >> "$root/results.csv"
    done
done
