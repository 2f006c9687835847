#!/usr/bin/env python3
"""Navigation or coordination: each agent of a team world alone (experiments/2026-12-23-each-agent-alone/).

    experiments/tools/solo.py split SET_DIR OUT_DIR
    experiments/tools/solo.py report TEAM_DIR SOLO_DIR SET_DIR [LABEL]

`split` writes, for every `{n}_{density}_{id}.map/.scen` world in SET_DIR,
n one-agent worlds `1_{density}_{id * n + a}` into OUT_DIR: the same map,
with agent a's start and goal only. Evaluate them with `cpl-actor eval
--agents 1`, and the team worlds with `--agents n`, with one network in
one acting mode.

`report` joins the two evaluations world by world. A team world is
*solo-solvable* when each of its agents, alone on the map, reaches its goal
within the cap. Perfect coordination could solve at most the solo-solvable
worlds (plus any the team solves though an agent fails alone, where the
others' presence happened to move it), so the solo-solvable worlds the
team fails are what a better team objective could still gain, and the
rest of the failures need better navigation. Prints one CSV row per
density and one for all:
label,density,worlds,team,solo_all,team_and_solo,team_only,solo_only,p_agent,p_agent_pow_n,
stuck_agents,stuck_also_alone,walled,walled_worlds
where p_agent is the share of agents that solve alone, and stuck_agents
counts the agents off their goals at the team episodes' last step, of which
stuck_also_alone fail alone too. A stuck agent is *walled* when the agents
standing on their own goals at the last step cut every free path from its
cell to its goal (SET_DIR's map, the other unfinished agents not counted):
only an agent that has arrived stepping aside lets it through.
walled_worlds counts the failed worlds with at least one walled agent.
Standard library only.
"""
import collections
import os
import re
import sys

from detours import field, grid
from stuck import load

NAME = re.compile(r"^(\d+)_([0-9.]+)_(\d+)\.(map|scen|txt)$")


def split(src, out):
    os.makedirs(out, exist_ok=True)
    worlds = 0
    for name in sorted(os.listdir(src)):
        m = NAME.match(name)
        if not m or m.group(4) != "scen":
            continue
        n, density, wid = int(m.group(1)), m.group(2), int(m.group(3))
        stem = f"{m.group(1)}_{density}_{wid}"
        map_path = os.path.join(src, stem + ".map")
        if not os.path.exists(map_path):
            sys.exit(f"{os.path.join(src, name)}: no map {stem}.map beside it")
        lines = open(os.path.join(src, name)).read().splitlines()
        rows = [l for l in lines[1:] if l.strip()]
        if not lines or not lines[0].startswith("version") or len(rows) < n:
            sys.exit(f"{os.path.join(src, name)}: expected a 'version' line and at least {n} agent rows, "
                     f"found {len(rows)}")
        text = open(map_path).read()
        for a, row in enumerate(rows[:n]):
            cols = row.split("\t")
            if len(cols) != 9:
                sys.exit(f"{os.path.join(src, name)}: agent row {a + 1} has {len(cols)} tab-separated columns, "
                         "expected 9")
            solo = f"1_{density}_{wid * n + a}"
            cols[1] = solo + ".map"
            with open(os.path.join(out, solo + ".map"), "w") as f:
                f.write(text)
            with open(os.path.join(out, solo + ".scen"), "w") as f:
                f.write(lines[0] + "\n" + "\t".join(cols) + "\n")
        worlds += 1
    if worlds == 0:
        sys.exit(f"{src}: no {{agents}}_{{density}}_{{id}}.scen worlds")
    print(f"{worlds} worlds split into {out}", file=sys.stderr)


def results(folder):
    """{(density, id): (agents, solved, goals, last cells, map file)} from an eval folder's result files."""
    out = {}
    for name in os.listdir(folder):
        m = NAME.match(name)
        if m and m.group(4) == "txt":
            path = os.path.join(folder, name)
            solved, goals, steps = load(path)
            map_file = field(open(path).read(), "map_file", path)
            out[(m.group(2), int(m.group(3)))] = (int(m.group(1)), solved, goals, steps[-1], map_file)
    if not out:
        sys.exit(f"{folder}: no result files ({{agents}}_{{density}}_{{id}}.txt)")
    return out


def reaches(rows, source, target, blocked):
    """Whether a free path leads from `source` to `target` that avoids the `blocked` cells."""
    seen = {source}
    queue = collections.deque([source])
    while queue:
        c = queue.popleft()
        if c == target:
            return True
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            x, y = c[0] + dx, c[1] + dy
            if (0 <= y < len(rows) and 0 <= x < len(rows[y]) and rows[y][x] == "." and (x, y) not in seen
                    and (x, y) not in blocked):
                seen.add((x, y))
                queue.append((x, y))
    return False


def walled(cells, last, goals):
    """(the agents on their goals at the last step, the stuck agents they wall in) for one team episode."""
    arrived = [b for b in range(len(goals)) if last[b] == goals[b]]
    blocked = {last[b] for b in arrived}
    stuck = [a for a in range(len(goals)) if last[a] != goals[a]]
    return arrived, [a for a in stuck if not reaches(cells, last[a], goals[a], blocked)]


def report(team_dir, solo_dir, set_dir, label):
    team, solo = results(team_dir), results(solo_dir)
    rows = collections.defaultdict(collections.Counter)
    for (density, wid), (n, solved, goals, last, map_file) in team.items():
        alone = []
        for a in range(n):
            key = (density, wid * n + a)
            if key not in solo:
                sys.exit(f"{solo_dir}: no result for agent {a} of world {n}_{density}_{wid} "
                         f"(1_{density}_{wid * n + a}.txt); split and evaluate the same set")
            s_agents, s_solved, s_goals, _, _ = solo[key]
            if s_agents != 1 or s_goals[0] != goals[a]:
                sys.exit(f"{solo_dir}: 1_{density}_{wid * n + a}.txt is not agent {a} of {n}_{density}_{wid} "
                         f"(goal {s_goals[0]} against {goals[a]})")
            alone.append(s_solved)
        stuck = [a for a in range(n) if last[a] != goals[a]]
        walled_in = 0
        if stuck:
            map_path = os.path.join(set_dir, map_file)
            if not os.path.exists(map_path):
                sys.exit(f"{team_dir}: world {n}_{density}_{wid} names map {map_file}, which {set_dir} lacks")
            walled_in = len(walled(grid(map_path), last, goals)[1])
        for c in (rows[density], rows["all"]):
            c["n"] = n
            c["worlds"] += 1
            c["team"] += solved
            c["solo_all"] += all(alone)
            c["team_and_solo"] += solved and all(alone)
            c["team_only"] += solved and not all(alone)
            c["solo_only"] += all(alone) and not solved
            c["agents"] += n
            c["agents_alone"] += sum(alone)
            c["stuck"] += len(stuck)
            c["stuck_alone"] += sum(not alone[a] for a in stuck)
            c["walled"] += walled_in
            c["walled_worlds"] += walled_in > 0
    print("label,density,worlds,team,solo_all,team_and_solo,team_only,solo_only,p_agent,p_agent_pow_n,"
          "stuck_agents,stuck_also_alone,walled,walled_worlds")
    for density in sorted(k for k in rows if k != "all") + ["all"]:
        c = rows[density]
        p = c["agents_alone"] / c["agents"]
        print(f"{label},{density},{c['worlds']},{c['team']},{c['solo_all']},{c['team_and_solo']},{c['team_only']},"
              f"{c['solo_only']},{p:.4f},{p ** c['n']:.4f},{c['stuck']},{c['stuck_alone']},{c['walled']},"
              f"{c['walled_worlds']}")


def main():
    args = sys.argv[1:]
    if len(args) == 3 and args[0] == "split":
        split(args[1], args[2])
    elif len(args) in (4, 5) and args[0] == "report":
        report(args[1], args[2], args[3], args[4] if len(args) == 5 else os.path.basename(args[1].rstrip("/")))
    else:
        sys.exit(__doc__.strip())


if __name__ == "__main__":
    main()
