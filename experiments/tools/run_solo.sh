#!/usr/bin/env bash
# Each agent of a team world alone (experiments/2026-12-23-each-agent-alone/):
# evaluate one network on an 8-agent world set and on the same set
# split into one-agent worlds, in one acting mode, and append the join's
# rows (experiments/tools/solo.py report) to ROOT/solo.csv.
#
#   experiments/tools/run_solo.sh ROOT LABEL NET SET_NAME SET_DIR MODE
#
# MODE is greedy, eps (epsilon 0.05), yN (greedy with --yield-after N),
# yNrR (and --yield-radius R), eps-yN or eps-yNrR. The split set is written once to
# ROOT/SET_NAME-solo. Result files stay in ROOT/LABEL-SET_NAME-MODE-{team,solo}.
# Needs cpl-actor on PATH; runs the evaluations on one thread each.
set -euo pipefail
root=$1 label=$2 net=$3 set_name=$4 set_dir=$5 mode=$6
here=$(cd "$(dirname "$0")" && pwd)
if [[ $mode =~ ^(eps|greedy)$ || $mode =~ ^(eps-)?y([0-9]+)(r([0-9]+))?$ ]]; then
    args=()
    [[ $mode != eps* ]] || args+=(--epsilon 0.05)
    [ -z "${BASH_REMATCH[2]:-}" ] || args+=(--yield-after "${BASH_REMATCH[2]}")
    [ -z "${BASH_REMATCH[4]:-}" ] || args+=(--yield-radius "${BASH_REMATCH[4]}")
else
    echo "run_solo.sh: unknown mode '$mode' (greedy, eps, yN, yNrR, eps-yN, eps-yNrR)" >&2; exit 2
fi
mkdir -p "$root"
solo_set="$root/$set_name-solo"
[ -d "$solo_set" ] || python3 "$here/solo.py" split "$set_dir" "$solo_set"
out="$root/$label-$set_name-$mode"
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-1}
cpl-actor eval --policy "checkpoint:$net" --instances "$set_dir" --agents 8 "${args[@]}" \
    --out "$out-team" --overwrite --quiet
cpl-actor eval --policy "checkpoint:$net" --instances "$solo_set" --agents 1 "${args[@]}" \
    --out "$out-solo" --overwrite --quiet
rows=$(python3 "$here/solo.py" report "$out-team" "$out-solo" "$set_dir" "$label-$set_name-$mode")
[ -e "$root/solo.csv" ] || head -1 <<< "$rows" > "$root/solo.csv"
tail -n +2 <<< "$rows" >> "$root/solo.csv"
tail -n +2 <<< "$rows"
