#!/usr/bin/env bash
# Evaluate one network on one world set the way the experiments' 8-agent
# tables do (experiments/README.md), in several acting modes, and append one
# row per density to
# ROOT/results.csv: label,set,mode,density,SR,MS,CA,TM.
#
#   experiments/tools/eval_8.sh ROOT LABEL NET SET_NAME SET_DIR [MODE ...]
#
# MODE is greedy, eps (epsilon 0.05, the paper's acting epsilon), r24
# (greedy, LSTM states afresh every 24 steps), eps-r24, unN (greedy with
# --unstick N) or eps-unN; the default is greedy and eps. A mode ending
# in -li (greedy-li, eps-li, un4-li) runs with --vertex-rule lowest-index;
# y4r5 is greedy with the evaluation yield rule (--yield-after 4
# --yield-radius 5).
# The validation sets are made with `cpl-actor generate --agents 8 --seed
# 4242 --density D` (D = 0, 0.1, 0.2, 0.3; 100 worlds each); the PICO set
# (../shared/benchmarks/pico-20x20, --agents 8) is for the final table
# only. Result files stay in ROOT/LABEL-SET_NAME-MODE.
# Needs cpl-actor on PATH.
set -euo pipefail
root=$1 label=$2 net=$3 set_name=$4 set_dir=$5
agents=${AGENTS:-8} # the team size (AGENTS=16 ...)
shift 5
modes=("$@")
[ ${#modes[@]} -gt 0 ] || modes=(greedy eps)
mkdir -p "$root"
[ -e "$root/results.csv" ] || echo "label,set,mode,density,SR,MS,CA,TM" > "$root/results.csv"
for mode in "${modes[@]}"; do
    rule=()
    base=$mode
    if [[ $mode == *-li ]]; then rule=(--vertex-rule lowest-index) base=${mode%-li}; fi
    case $base in
        greedy) args=() ;;
        eps) args=(--epsilon 0.05) ;;
        r24) args=(--lstm-reset 24) ;;
        eps-r24) args=(--epsilon 0.05 --lstm-reset 24) ;;
        eps-un*) args=(--epsilon 0.05 --unstick "${base#eps-un}") ;;
        un*) args=(--unstick "${base#un}") ;;
        y4r5) args=(--yield-after 4 --yield-radius 5) ;;
        *) echo "eval_8.sh: unknown mode '$mode' (greedy, eps, r24, eps-r24, unN, eps-unN, y4r5, each with or without -li)" >&2; exit 2 ;;
    esac
    out="$root/$label-$set_name-$mode"
    cpl-actor eval --policy "checkpoint:$net" --instances "$set_dir" --agents "$agents" "${args[@]}" \
        "${rule[@]}" --out "$out" --overwrite --quiet
    # summary.csv: agents,density,instances,CA,CO,SR,MS,CR,TM
    awk -F, -v l="$label" -v s="$set_name" -v m="$mode" \
        'NR > 1 { print l "," s "," m "," $2 "," $6 "," $7 "," $4 "," $9 }' "$out/summary.csv" >> "$root/results.csv"
done
