#!/usr/bin/env bash
# The cheap proxy for issue 12's first bottleneck: stage 1 alone (one agent,
# 20x20, 0-30 % obstacles, configs/cpl-8.toml's stage-1 budget of 1,500
# episodes, no early stop), then the stage-1 network evaluated greedily,
# alone, on fixed validation worlds (never the PICO test worlds).
#
#   experiments/tools/stage1_proxy.sh ROOT NAME SEED [--set KEY=VALUE ...]
#
# Trains into ROOT/NAME-sSEED (resuming it if it is there), evaluates into
# ROOT/NAME-sSEED/val-<density>, and appends one line per density to
# ROOT/results.csv: name,seed,density,worlds,SR,MS (and one per density for
# NAME-r24, the same network with its LSTM reset every 24 steps). The validation worlds
# are made once in ROOT/val/ with `cpl-actor generate --agents 1 --seed 777`
# (200 per density). Needs the release binaries on PATH.
#
# Since 139759e configs/cpl-8.toml holds the heuristic-vector experiment's `hdvp`
# settings, so the proxy's plain run is `hdvp` now. Its earlier baseline
# (`hd`) is `--set env.heuristic_vector=false --set train.progress_reward=0.0
# --set train.progress_in_team_reward=false`.
set -euo pipefail
root=$1 name=$2 seed=$3
shift 3
run="$root/$name-s$seed"
mkdir -p "$root"
for d in 0.2 0.3; do
    if [ ! -d "$root/val/$d" ]; then
        cpl-actor generate --size 20 --density "$d" --agents 1 --count 200 --seed 777 --out "$root/val/$d"
    fi
done
resume=()
[ -e "$run/checkpoint.json" ] && resume=(--resume)
cpl-learner train --config configs/cpl-8.toml --out "$run" --seed "$seed" "${resume[@]}" \
    --set curriculum.last_stage=1 --set curriculum.success_threshold=0 --set run.time_limit_secs=0 --set run.final_eval_worlds=0 "$@"
# Each network is evaluated twice: as the paper executes it, and with its
# LSTM state reset every 24 steps (the training rows' burn-in + sequence),
# the second under the name NAME-r24.
for d in 0.2 0.3; do
    for reset in "" 24; do
        out="$run/val-$d${reset:+-r$reset}"
        cpl-actor eval --policy "checkpoint:$run/stage1.safetensors" --instances "$root/val/$d" --out "$out" \
            --overwrite --quiet ${reset:+--lstm-reset $reset}
        # summary.csv: agents,density,instances,CA,CO,SR,MS,...
        awk -F, -v n="$name${reset:+-r$reset}" -v s="$seed" 'NR == 2 { print n "," s "," $2 "," $3 "," $6 "," $7 }' \
            "$out/summary.csv" >> "$root/results.csv"
    done
done
