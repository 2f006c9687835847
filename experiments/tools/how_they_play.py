#!/usr/bin/env python3
"""How two policies play the same worlds, beyond which they solve
(experiments/2026-12-24-shipping-standoffs-config/).

    experiments/tools/how_they_play.py A_DIR B_DIR

A_DIR and B_DIR are two `cpl-actor eval --out` folders over one instance
set. Prints, first, B - A world by world (mean and standard error): agent
collisions (CA) over all worlds and over the worlds both solve, and
makespan and moves over the worlds both solve; then, per folder and over
the worlds both solve, each agent's moves before its first arrival on its
goal and after it, and the times an agent steps off its goal. Standard
library only; the files are read by stuck.py's `load` and detours.py's
`field`.
"""
import math
import os
import statistics
import sys

from detours import field
from stuck import load


def moves(path):
    """(solved, moves before the first arrival, moves after it, goal leavings) of one result file."""
    solved, goals, steps = load(path)
    before = after = leavings = 0
    for a, goal in enumerate(goals):
        arrived = False
        for prev, cur in zip(steps, steps[1:]):
            arrived = arrived or prev[a] == goal
            if cur[a] != prev[a]:
                if arrived:
                    after += 1
                else:
                    before += 1
            if prev[a] == goal and cur[a] != goal:
                leavings += 1
    return solved, before, after, leavings


def header(path):
    """{"makespan", "ca", "tm"} of one result file's header."""
    text = open(path).read()
    return {name: int(field(text, name, path)) for name in ("makespan", "ca", "tm")}


def folder(path):
    names = [name for name in os.listdir(path) if name.endswith(".txt")]
    return {name: (moves(os.path.join(path, name)), header(os.path.join(path, name))) for name in names}


def difference(a, b, keys, field):
    d = [b[k][1][field] - a[k][1][field] for k in keys]
    return f"{statistics.mean(d):+.2f} +- {statistics.stdev(d) / math.sqrt(len(d)):.2f}"


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = folder(sys.argv[1]), folder(sys.argv[2])
    common = sorted(set(a) & set(b))
    both = [k for k in common if a[k][0][0] and b[k][0][0]]
    if len(both) < 2:
        sys.exit("fewer than two worlds solved by both")
    print(f"B - A per world: CA {difference(a, b, common, 'ca')} ({len(common)} worlds); on the {len(both)} "
          f"both solve, CA {difference(a, b, both, 'ca')}, MS {difference(a, b, both, 'makespan')}, "
          f"moves {difference(a, b, both, 'tm')}")
    for path, runs in ((sys.argv[1], a), (sys.argv[2], b)):
        mean = lambda i: statistics.mean(runs[k][0][i] for k in both)
        print(f"{path}: {len(both)} worlds both solve; per world, moves before the first arrival {mean(1):.1f}, "
              f"after it {mean(2):.1f}, goal leavings {mean(3):.2f}")


if __name__ == "__main__":
    main()
