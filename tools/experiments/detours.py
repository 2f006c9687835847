#!/usr/bin/env python3
"""Single-agent results by the detour their world asks for.

    tools/experiments/detours.py EVAL_DIR INSTANCES_DIR [LABEL]

EVAL_DIR is what `cpl-actor eval --out` wrote for one-agent instances (one
result file per instance, `solution=` listing the agent's cell per
timestep); INSTANCES_DIR holds the `.map` files they name. The detour of a
world is its shortest free path from start to goal minus the Manhattan
distance (always even on a 4-connected grid): 0 when walking straight
toward the goal can work. Prints one CSV row per detour bucket,
`label,detour,worlds,solved,SR`, then one row
`label,oscillating,failed,n,share`: the failed episodes whose last 60
timesteps visit at most 2 cells (an agent stepping back and forth).
Standard library only.
"""
import collections
import os
import re
import sys

BUCKETS = [(0, 0), (1, 2), (3, 4), (5, 8), (9, 10**9)]
TAIL = 60


def grid(path):
    lines = open(path).read().split("\n")
    return [r for r in lines[lines.index("map") + 1:] if r]


def shortest(rows, start, goal):
    dist = {start: 0}
    queue = collections.deque([start])
    while queue:
        c = queue.popleft()
        if c == goal:
            return dist[c]
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            x, y = c[0] + dx, c[1] + dy
            if 0 <= y < len(rows) and 0 <= x < len(rows[y]) and rows[y][x] == "." and (x, y) not in dist:
                dist[(x, y)] = dist[c] + 1
                queue.append((x, y))
    return None


def field(text, name, path):
    m = re.search(rf"^{name}=(.*)$", text, re.M)
    if not m:
        sys.exit(f"{path}: no `{name}=` line")
    return m.group(1)


def main():
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    results, instances = sys.argv[1], sys.argv[2]
    label = sys.argv[3] if len(sys.argv) == 4 else os.path.basename(results.rstrip("/"))
    rows_by_bucket = collections.defaultdict(lambda: [0, 0])
    failed = oscillating = 0
    for name in sorted(os.listdir(results)):
        if not name.endswith(".txt"):
            continue
        path = os.path.join(results, name)
        text = open(path).read()
        agents = field(text, "agents", path)
        if agents != "1":
            sys.exit(f"{path}: {agents} agents; this reads one-agent results only")
        solved = field(text, "solved", path) == "1"
        start = tuple(map(int, re.findall(r"\d+", field(text, "starts", path))))
        goal = tuple(map(int, re.findall(r"\d+", field(text, "goals", path))))
        cells = re.findall(r"^\d+:\((\d+),(\d+)\),", text, re.M)
        map_path = os.path.join(instances, field(text, "map_file", path))
        path_len = shortest(grid(map_path), start, goal)
        if path_len is None:
            sys.exit(f"{map_path}: no free path from {start} to {goal}")
        detour = path_len - abs(start[0] - goal[0]) - abs(start[1] - goal[1])
        bucket = next(b for b in BUCKETS if b[0] <= detour <= b[1])
        rows_by_bucket[bucket][0] += 1
        rows_by_bucket[bucket][1] += solved
        if not solved:
            failed += 1
            oscillating += len(set(cells[-TAIL:])) <= 2
    print("label,detour,worlds,solved,SR")
    for lo, hi in BUCKETS:
        n, ok = rows_by_bucket[(lo, hi)]
        span = str(lo) if lo == hi else (f"{lo}+" if hi >= 10**9 else f"{lo}-{hi}")
        print(f"{label},{span},{n},{ok},{100 * ok / n if n else 0:.1f}")
    print(f"{label},oscillating,{failed},{oscillating},{100 * oscillating / failed if failed else 0:.1f}")


if __name__ == "__main__":
    main()
