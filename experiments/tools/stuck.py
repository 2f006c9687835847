#!/usr/bin/env python3
"""How the agents of failed episodes end up (experiments/2026-12-18-greedy-deadlocks-unstick/).

    experiments/tools/stuck.py RESULTS_DIR [DENSITY ...]

For each density (the `{agents}_{density}_{id}.txt` result files of one
`cpl-actor eval` in RESULTS_DIR; all densities there by default), over the
unsolved episodes, each agent not on its goal at the cap is counted by what
it did in the last 50 timesteps:
- still: stood on one cell;
- shuttle: stepped between two cells;
- wander: visited three or more.
A still agent is "paired" when another still, unfinished agent stands one or
two cells from it (a swap, or one cell both keep asking for). "deadlock only"
counts the failed episodes whose unfinished agents are all paired.
Standard library only.
"""
import collections
import glob
import os
import re
import sys

from detours import field

POS = re.compile(r"\((\d+),(\d+)\)")
WINDOW = 50


def load(path):
    text = open(path).read()
    goals = [tuple(map(int, p)) for p in POS.findall(field(text, "goals", path))]
    steps = [[tuple(map(int, p)) for p in POS.findall(s)] for s in re.findall(r"^\d+:(.*)$", text, re.M)]
    if not steps or any(len(s) != len(goals) for s in steps):
        sys.exit(f"{path}: expected timestep lines `t:(x,y),...` with one cell per goal ({len(goals)})")
    return field(text, "solved", path) == "1", goals, steps


def classify(files):
    c = collections.Counter()
    for path in files:
        solved, goals, steps = load(path)
        if solved:
            continue
        c["failed"] += 1
        last = steps[-WINDOW:]
        unfinished = [a for a in range(len(goals)) if steps[-1][a] != goals[a]]
        cells = {a: {t[a] for t in last} for a in unfinished}
        still = [a for a in unfinished if len(cells[a]) == 1]
        near = lambda a, b: abs(steps[-1][a][0] - steps[-1][b][0]) + abs(steps[-1][a][1] - steps[-1][b][1]) <= 2
        paired = {a for a in still if any(b != a and near(a, b) for b in still)}
        c["unfinished"] += len(unfinished)
        c["still"] += len(still)
        c["paired"] += len(paired)
        c["shuttle"] += sum(len(cells[a]) == 2 for a in unfinished)
        c["wander"] += sum(len(cells[a]) > 2 for a in unfinished)
        c["deadlock only"] += bool(unfinished) and set(unfinished) == paired
    return c


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    root = sys.argv[1]
    files = glob.glob(os.path.join(root, "*_*_*.txt"))
    densities = sys.argv[2:] or sorted({os.path.basename(f).split("_")[1] for f in files}, key=float)
    keys = ["failed", "deadlock only", "unfinished", "still", "paired", "shuttle", "wander"]
    print("density," + ",".join(k.replace(" ", "_") for k in keys))
    for d in densities:
        c = classify([f for f in files if os.path.basename(f).split("_")[1] == d])
        print(d + "," + ",".join(str(c[k]) for k in keys))


if __name__ == "__main__":
    main()
