#!/usr/bin/env python3
"""How far walled agents wait from the agents that wall them in (experiments/2026-12-23-arrived-agents-yield/).

    experiments/tools/wallers.py TEAM_DIR SET_DIR [DENSITY]

For the failed worlds of one team evaluation (at DENSITY, 0.3 by default),
takes each *walled* agent (experiments/tools/solo.py: off its goal at the
last step, every free path to its goal cut by agents standing on their own
goals) and asks whether one arrived agent alone walls it in (moving that
one frees a path) or it takes several; for the first kind, how many grid
steps (Manhattan, 4 meaning 4 or more) lie between the walled agent and
that arrived agent. Prints CSV: density,walled,one_waller,several,
distance_1,distance_2,distance_3,distance_4_or_more. Standard library only.
"""
import collections
import os
import sys

from detours import grid
from solo import reaches, results, walled


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__.strip())
    team_dir, set_dir = sys.argv[1], sys.argv[2]
    density = sys.argv[3] if len(sys.argv) == 4 else "0.3"
    c = collections.Counter()
    for (d, _), (n, solved, goals, last, map_file) in sorted(results(team_dir).items()):
        if float(d) != float(density) or solved:
            continue
        cells = grid(os.path.join(set_dir, map_file))
        arrived, walled_in = walled(cells, last, goals)
        for a in walled_in:
            c["walled"] += 1
            one = [b for b in arrived if reaches(cells, last[a], goals[a], {last[x] for x in arrived if x != b})]
            if not one:
                c["several"] += 1
                continue
            c["one"] += 1
            (x, y), (u, v) = last[a], last[one[0]]
            c[min(abs(x - u) + abs(y - v), 4)] += 1
    print("density,walled,one_waller,several,distance_1,distance_2,distance_3,distance_4_or_more")
    print(f"{density},{c['walled']},{c['one']},{c['several']},{c[1]},{c[2]},{c[3]},{c[4]}")


if __name__ == "__main__":
    main()
