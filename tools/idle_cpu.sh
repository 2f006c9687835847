#!/usr/bin/env bash
# Waiting costs nothing: the CPU a `cpl-learner serve` with no actor joined,
# and a shared-memory `cpl-actor run` with no learner there, use while they
# wait (user + system, from /proc/<pid>/stat, summed over all threads).
# Usage: tools/idle_cpu.sh [seconds]   (release binaries in target/release)
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-30}
bin=target/release
tmp=$(mktemp -d)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$tmp"' EXIT
tick=$(getconf CLK_TCK)
cpu() { awk '{ sub(/.*\) /, ""); print $12 + $13 }' "/proc/$1/stat"; }
measure() { # name pid
    sleep 3 # past start-up
    local a b
    a=$(cpu "$2"); sleep "$secs"; b=$(cpu "$2")
    awk -v n="$1" -v a="$a" -v b="$b" -v t="$tick" -v s="$secs" \
        'BEGIN { printf "%-40s %6.3f %% of a core (%d ticks in %d s)\n", n, 100 * (b - a) / t / s, b - a, s }'
}
"$bin/cpl-learner" serve --config configs/smoke.toml --out "$tmp/run" --grpc 127.0.0.1:0 --shm "idle-$$" \
    >"$tmp/serve.log" 2>&1 &
measure "serve, no actor joined (gRPC + shm)" $!
kill %1; wait %1 2>/dev/null || true
"$bin/cpl-actor" run --shm "nobody-$$" >"$tmp/actor.log" 2>&1 &
measure "shm actor, no learner serving its run" $!
