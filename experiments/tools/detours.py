#!/usr/bin/env python3
"""Single-agent results by the detour their world asks for.

    experiments/tools/detours.py EVAL_DIR INSTANCES_DIR [LABEL]

EVAL_DIR is what `cpl-actor eval --out` wrote for one-agent instances (one
result file per instance, `solution=` listing the agent's cell per
timestep); INSTANCES_DIR holds the `.map` files they name. The detour of a
world is its shortest free path from start to goal minus the Manhattan
distance (always even on a 4-connected grid): 0 when walking straight
toward the goal can work. Prints one CSV row per detour bucket,
`label,detour,worlds,solved,SR`, then the same per bucket of the shortest
path's length, `label,path,worlds,solved,SR`, then one row
`label,oscillating,failed,n,share`: the failed episodes whose last 60
timesteps visit at most 2 cells (an agent stepping back and forth), and
one `label,oscillating_at,n,median,mean` with the shortest-path distance
to the goal of the nearer of those cells. Standard library only.
"""
import collections
import os
import re
import sys

BUCKETS = [(0, 0), (1, 2), (3, 4), (5, 8), (9, 10**9)]
PATH_BUCKETS = [(0, 9), (10, 19), (20, 29), (30, 10**9)]
TAIL = 60


def grid(path):
    lines = open(path).read().split("\n")
    return [r for r in lines[lines.index("map") + 1:] if r]


def distances(rows, source):
    """Shortest free-path distance from `source` to every cell it reaches."""
    dist = {source: 0}
    queue = collections.deque([source])
    while queue:
        c = queue.popleft()
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            x, y = c[0] + dx, c[1] + dy
            if 0 <= y < len(rows) and 0 <= x < len(rows[y]) and rows[y][x] == "." and (x, y) not in dist:
                dist[(x, y)] = dist[c] + 1
                queue.append((x, y))
    return dist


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
    rows_by_path = collections.defaultdict(lambda: [0, 0])
    failed = oscillating = 0
    oscillating_at = []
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
        cells = [tuple(map(int, c)) for c in re.findall(r"^\d+:\((\d+),(\d+)\),", text, re.M)]
        map_path = os.path.join(instances, field(text, "map_file", path))
        to_goal = distances(grid(map_path), goal)
        path_len = to_goal.get(start)
        if path_len is None:
            sys.exit(f"{map_path}: no free path from {start} to {goal}")
        detour = path_len - abs(start[0] - goal[0]) - abs(start[1] - goal[1])
        bucket = next(b for b in BUCKETS if b[0] <= detour <= b[1])
        rows_by_bucket[bucket][0] += 1
        rows_by_bucket[bucket][1] += solved
        span = next(b for b in PATH_BUCKETS if b[0] <= path_len <= b[1])
        rows_by_path[span][0] += 1
        rows_by_path[span][1] += solved
        if not solved:
            failed += 1
            tail = set(cells[-TAIL:])
            if len(tail) <= 2:
                oscillating += 1
                oscillating_at.append(min(to_goal[c] for c in tail))
    for what, buckets, rows in (("detour", BUCKETS, rows_by_bucket), ("path", PATH_BUCKETS, rows_by_path)):
        print(f"label,{what},worlds,solved,SR")
        for lo, hi in buckets:
            n, ok = rows[(lo, hi)]
            span = str(lo) if lo == hi else (f"{lo}+" if hi >= 10**9 else f"{lo}-{hi}")
            print(f"{label},{span},{n},{ok},{100 * ok / n if n else 0:.1f}")
    print(f"{label},oscillating,{failed},{oscillating},{100 * oscillating / failed if failed else 0:.1f}")
    at = sorted(oscillating_at)
    median = at[len(at) // 2] if at else 0
    mean = sum(at) / len(at) if at else 0
    print(f"{label},oscillating_at,{len(at)},{median},{mean:.1f}")


if __name__ == "__main__":
    main()
