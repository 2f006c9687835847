//! Black-box tests of the `cpl-actor` binary: `generate`, `eval`, their
//! refusals, and the result files checked by the independent checker
//! (`tools/check_results.py`, which shares no code with the writer).

#[path = "../../common/tests/support/benchmarks.rs"]
mod benchmarks;
mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use benchmarks::shared_benchmarks;
use support::{fails, ok, repo, s, tmp};

/// Runs the independent checker with `extra` options; fails on any
/// violation, and returns its last line.
fn check(instances: &Path, results: &Path, extra: &[&str]) -> String {
    let out = Command::new("python3")
        .arg(repo().join("tools/check_results.py"))
        .args(["--instances", s(instances), "--results", s(results)])
        .args(extra)
        .output()
        .expect("python3 is needed for the independent result checker");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "checker found violations:\n{}", &stdout[..stdout.len().min(4000)]);
    stdout.lines().last().unwrap_or_default().to_string()
}

/// summary.csv rows: agents, the density as written, and the other columns
/// as numbers in header order (instances, CA, CO, SR, MS, CR, TM, then the
/// reference's). A field that is not a number fails, so columns cannot
/// shift; the one field allowed empty is MS_gap (no instance solved by
/// both), read as NaN.
fn summary(dir: &Path) -> Vec<(usize, String, Vec<f64>)> {
    let text = std::fs::read_to_string(dir.join("summary.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header[..9], ["agents", "density", "instances", "CA", "CO", "SR", "MS", "CR", "TM"]);
    lines
        .enumerate()
        .map(|(i, l)| {
            let at = format!("summary.csv line {}", i + 2);
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), header.len(), "{at} has {} fields, the header {}: {l}", f.len(), header.len());
            let number = |(&column, &v): (&&str, &&str)| match (column, v) {
                ("MS_gap", "") => f64::NAN,
                _ => v.parse().unwrap_or_else(|_| panic!("{at}: {column} '{v}' is not a number")),
            };
            let agents = f[0].parse().unwrap_or_else(|_| panic!("{at}: agents '{}' is not a number", f[0]));
            (agents, f[1].to_string(), header[2..].iter().zip(&f[2..]).map(number).collect())
        })
        .collect()
}

#[test]
fn generate_is_deterministic_and_readable() {
    let a = tmp("gen-a");
    let b = tmp("gen-b");
    for dir in [&a, &b] {
        ok(&["generate", "--size", "12", "--density", "0.2", "--agents", "5", "--count", "4", "--seed", "9", "--out", s(dir)]);
    }
    let mut names: Vec<String> =
        std::fs::read_dir(&a).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    assert_eq!(names.len(), 8);
    assert_eq!(&names[..2], ["5_0.2_0.map", "5_0.2_0.scen"]);
    for n in &names {
        assert_eq!(std::fs::read(a.join(n)).unwrap(), std::fs::read(b.join(n)).unwrap(), "{n} differs between runs");
    }
    let inst = cpl_common::movingai::read_instance(&a.join("5_0.2_3.map"), &a.join("5_0.2_3.scen"), None).unwrap();
    assert_eq!((inst.grid.width(), inst.num_agents()), (12, 5));
    // A different seed gives different worlds.
    let c = tmp("gen-c");
    ok(&["generate", "--size", "12", "--density", "0.2", "--agents", "5", "--count", "1", "--seed", "10", "--out", s(&c)]);
    assert_ne!(std::fs::read(a.join("5_0.2_0.map")).unwrap(), std::fs::read(c.join("5_0.2_0.map")).unwrap());
}

#[test]
fn generate_refuses_bad_specs() {
    let d = tmp("gen-bad");
    assert!(fails(&["generate", "--density", "1.5", "--out", s(&d)]).contains("density 1.5 is out of range"));
    assert!(fails(&["generate", "--agents", "0", "--out", s(&d)]).contains("agent count 0"));
    assert!(fails(&["generate", "--size", "2", "--agents", "9", "--out", s(&d)]).contains("room for 9 agents"));
}

#[test]
fn eval_refusals_say_what_is_wrong() {
    let out = tmp("eval-refusals");
    let inst = tmp("eval-refusals-inst");
    ok(&["generate", "--size", "8", "--agents", "3", "--count", "2", "--out", s(&inst)]);
    let e = fails(&["eval", "--policy", "astar", "--instances", s(&inst), "--out", s(&out)]);
    assert!(e.contains("unknown policy 'astar': expected one of random, greedy, pibt"), "{e}");
    let e = fails(&["eval", "--policy", "pibt", "--instances", "/nonexistent/cpl", "--out", s(&out)]);
    assert!(e.contains("/nonexistent/cpl does not exist"), "{e}");
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst), "--agents", "64", "--out", s(&out)]);
    assert!(e.contains("no instances in") && e.contains("agents 64"), "{e}");
    // A malformed map is named with its line before anything runs.
    std::fs::write(inst.join("3_0.0_1.map"), "type octile\nheight 8\nwidth 8\nmap\n........\n...x....\n").unwrap();
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out)]);
    assert!(e.contains("3_0.0_1.map:6: column 3: 'x' is not a map cell"), "{e}");
    assert!(!out.join("3_0.0_0.txt").exists(), "nothing runs when an instance is malformed");
    // A scenario that does not fit its map.
    let inst2 = tmp("eval-refusals-inst2");
    std::fs::write(inst2.join("2_0.0_0.map"), "type octile\nheight 2\nwidth 3\nmap\n...\n.@.\n").unwrap();
    let rows = "0\t2_0.0_0.map\t3\t2\t0\t0\t2\t1\t3\n0\t2_0.0_0.map\t3\t2\t1\t1\t0\t1\t1\n";
    std::fs::write(inst2.join("2_0.0_0.scen"), format!("version 1\n{rows}")).unwrap();
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst2), "--out", s(&out)]);
    assert!(e.contains("2_0.0_0.scen:3: start (1,1) is on an obstacle"), "{e}");
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out), "--reference", "/nonexistent.csv"]);
    assert!(e.contains("cannot read /nonexistent.csv"), "{e}");
}

#[test]
fn eval_on_generated_worlds_passes_the_checker() {
    let inst = tmp("gen-eval-inst");
    for (d, k) in [("0.0", "6"), ("0.3", "12")] {
        ok(&["generate", "--size", "14", "--density", d, "--agents", k, "--count", "15", "--seed", "3", "--out", s(&inst)]);
    }
    for policy in ["random", "greedy", "pibt"] {
        let out = tmp(&format!("gen-eval-{policy}"));
        ok(&["eval", "--policy", policy, "--instances", s(&inst), "--out", s(&out), "--quiet", "--max-steps", "64"]);
        // The checker's cap must match the run's.
        let checked = check(&inst, &out, &["--max-steps", "64", "--require-all"]);
        assert_eq!(checked, "checked 30 files: 0 violations", "{policy}");
        let cells = summary(&out);
        assert_eq!(cells.len(), 2);
        assert_eq!(cells[0].2[0], 15.0);
        let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
        for column in ["CA: collisions with agents", "CO: collisions with obstacles", "SR %: success rate"] {
            assert!(md.contains(&format!("- {column}")), "summary.md has no legend for {column}: {md}");
        }
        for column in ["MS: makespan", "CR: collision rate, CA / MS", "TM: total moves, the moves (not time)"] {
            assert!(md.contains(&format!("- {column}")), "summary.md has no legend for {column}: {md}");
        }
        if policy == "random" {
            // Random moves hardly ever solve 12 agents in 64 steps.
            assert!(cells[1].2[3] < 50.0, "{cells:?}");
        }
    }
}

#[test]
fn eval_selects_by_agents_and_density() {
    let out = tmp("filter");
    let bench = shared_benchmarks().join("pico-20x20");
    ok(&["eval", "--policy", "greedy", "--instances", s(&bench), "--agents", "8", "--agents", "16", "--density", "0.1", "--out", s(&out), "--quiet"]);
    let cells = summary(&out);
    let keys: Vec<(usize, &str)> = cells.iter().map(|(a, d, _)| (*a, d.as_str())).collect();
    assert_eq!(keys, [(8, "0.1"), (16, "0.1")]);
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 202, "200 result files and two summaries");
}

/// Kei18's pypibt on the same 1,600 worlds, 256-step cap, tie-breaking
/// seeds 0-2, as `tools/pypibt_reference.py` wrote it: the lowest and highest
/// SR % over the seeds, per (agents, density) cell.
fn pypibt_sr() -> Vec<((usize, String), (f64, f64))> {
    let path = repo().join("tools/pypibt-pico-20x20.csv");
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("instance,agents,density,seed,solved,makespan"));
    // (agents, density) -> seed -> (solved, worlds)
    let mut cells = std::collections::BTreeMap::<(usize, String), std::collections::BTreeMap<u64, (u32, u32)>>::new();
    for (i, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), 6, "{} line {}: {l}", path.display(), i + 2);
        let num = |k: usize| f[k].parse::<u64>().unwrap_or_else(|_| panic!("{} line {}: {l}", path.display(), i + 2));
        let cell = cells.entry((num(1) as usize, f[2].to_string())).or_default().entry(num(3)).or_default();
        cell.0 += num(4) as u32;
        cell.1 += 1;
    }
    cells
        .into_iter()
        .map(|(cell, seeds)| {
            assert_eq!(seeds.len(), 3, "{cell:?}: three seeds");
            let srs = seeds.values().map(|&(solved, n)| 100.0 * f64::from(solved) / f64::from(n));
            (cell, srs.fold((f64::MAX, f64::MIN), |(lo, hi), sr| (lo.min(sr), hi.max(sr))))
        })
        .collect()
}

#[test]
fn pibt_and_greedy_on_the_shared_benchmark() {
    let bench = shared_benchmarks();
    let instances = bench.join("pico-20x20");
    let reference = bench.join("pico-20x20-lacam.csv");
    for policy in ["pibt", "greedy"] {
        let out = tmp(&format!("pico-{policy}"));
        ok(&["eval", "--policy", policy, "--instances", s(&instances), "--out", s(&out), "--reference", s(&reference), "--quiet"]);
        assert_eq!(check(&instances, &out, &["--require-all"]), "checked 1600 files: 0 violations");
        let cells = summary(&out);
        assert_eq!(cells.len(), 16);
        let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
        assert!(md.contains("pico-20x20-lacam SR %"), "{md}");
        assert!(md.contains("- MS gap: the policy's makespan minus pico-20x20-lacam's"), "{md}");
        if policy == "pibt" {
            let reference = pypibt_sr();
            assert_eq!(reference.len(), 16, "pypibt's 16 cells");
            for ((agents, density), (lo, hi)) in reference {
                let cell = cells.iter().find(|c| c.0 == agents && c.1 == density);
                let (_, _, v) = cell.unwrap_or_else(|| panic!("no {agents}-agent cell at {density}"));
                let sr = v[3];
                assert!(
                    sr >= lo - 8.0 && sr <= hi + 8.0,
                    "pibt SR {sr} at {agents} agents, density {density}: over 8 points from pypibt's {lo}-{hi}"
                );
                assert_eq!(v[1], 0.0, "PIBT plans are collision-free, so CA must be 0");
            }
        }
    }
}

/// LaCAM, the complete search baseline, against the reference file beside
/// the set (LaCAM, 5 s a world): within 3 points of its SR in every 8- and
/// 16-agent cell even at a 1 s budget, and collision-free by the
/// independent checker. (At 5 s, all 16 cells are within 3 points:
/// docs/baselines.md.) Misused budgets are refused.
#[test]
fn lacam_matches_the_reference_file() {
    let bench = shared_benchmarks();
    let instances = bench.join("pico-20x20");
    let reference = bench.join("pico-20x20-lacam.csv");
    let out = tmp("pico-lacam");
    let args = ["eval", "--policy", "lacam", "--time-budget", "1", "--agents", "8", "--agents", "16"];
    ok(&[&args[..], &["--instances", s(&instances), "--out", s(&out), "--reference", s(&reference), "--quiet"]].concat());
    assert_eq!(check(&instances, &out, &[]), "checked 800 files: 0 violations");
    let cells = summary(&out);
    assert_eq!(cells.len(), 8);
    for (agents, density, v) in &cells {
        // SR, and the reference's (after MS, CR, TM, SoC and its instances).
        let (sr, reference_sr) = (v[3], v[9]);
        assert!(sr >= reference_sr - 3.0, "lacam SR {sr} at {agents} agents, {density}: the reference has {reference_sr}");
        assert_eq!(v[1], 0.0, "LaCAM's plans are collision-free, so CA must be 0");
    }
    let e = fails(&["eval", "--policy", "pibt", "--time-budget", "1", "--instances", s(&instances), "--out", s(&tmp("x"))]);
    assert!(e.contains("--time-budget applies only to lacam and guided-lacam:"), "{e}");
    let e = fails(&["eval", "--policy", "lacam", "--time-budget", "0", "--instances", s(&instances), "--out", s(&tmp("y"))]);
    assert!(e.contains("--time-budget 0: expected seconds in (0, 3600]"), "{e}");
}

#[test]
fn checker_self_tests_pass() {
    // The checker is only worth trusting if it flags what it should.
    let out = Command::new("python3")
        .args(["-m", "unittest", "-q", "tools/test_check_results.py"])
        .current_dir(repo())
        .output()
        .expect("python3 is needed for the independent result checker");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// The shipped model still loads and acts as measured with today's code (a
/// change to the observation or the network would break it): greedy on the
/// 100 8-agent worlds at 0 % of the benchmark, where it solved 96 %
/// (docs/learning.md). Greedy evaluation is deterministic: here it gives
/// the recorded figure exactly.
#[test]
fn the_shipped_model_reproduces_its_recorded_figure() {
    let instances = shared_benchmarks().join("pico-20x20");
    let model = repo().join("models/cpl-8.safetensors");
    let out = tmp("shipped-model");
    let policy = format!("checkpoint:{}", s(&model));
    ok(&["eval", "--policy", &policy, "--instances", s(&instances), "--agents", "8", "--density", "0", "--out", s(&out), "--quiet"]);
    // The independent checker, over the result files there are (not all 1,600).
    assert_eq!(check(&instances, &out, &[]), "checked 100 files: 0 violations");
    let cells = summary(&out);
    assert_eq!(cells.len(), 1);
    let (sr, ms) = (cells[0].2[3], cells[0].2[4]);
    // A floor well under the recorded figure: a network loaded wrongly acts
    // all but at random, and random legal moves solve none of the 1,600
    // benchmark worlds (docs/baselines.md).
    assert!(sr >= 50.0 && ms <= 150.0, "models/cpl-8 greedy at 8 agents, 0 %: SR {sr}, MS {ms}, below the floor");
    // The recorded figure is 96 % and MS 37.60, exactly, on this machine.
    // Another CPU's matrix kernels (other SIMD widths, FMA or not) round
    // differently, and a near-tie between two actions may then flip in a
    // few of the 100 episodes: the pin allows 2 episodes either way (an
    // episode that flips to or from the step cap moves MS by up to 2.3).
    assert!(
        (sr - 96.0).abs() <= 2.0 && (ms - 37.60).abs() <= 5.0,
        "models/cpl-8 greedy at 8 agents, 0 %: SR {sr}, MS {ms}; recorded 96 and 37.60"
    );
}

/// The larger teams' shipped networks, each on 20 worlds of its own team
/// size at 10 % made for this test (a fixed seed, not the validation sets,
/// never the benchmark): a floor far under what each solved on its
/// validation worlds (docs/learning.md), which a network loaded wrongly or
/// driving the wrong team size falls through, and no conflict.
#[test]
fn the_larger_teams_shipped_networks_solve_their_own_teams() {
    for (model, agents, floor) in [("models/cpl-16.safetensors", "16", 60.0), ("models/cpl-32.safetensors", "32", 10.0)] {
        let worlds = tmp(&format!("shipped-{agents}-worlds"));
        ok(&["generate", "--agents", agents, "--density", "0.1", "--count", "20", "--seed", "7700", "--out", s(&worlds)]);
        let out = tmp(&format!("shipped-{agents}"));
        let policy = format!("checkpoint:{}", s(&repo().join(model)));
        ok(&["eval", "--policy", &policy, "--instances", s(&worlds), "--agents", agents, "--out", s(&out), "--quiet"]);
        assert_eq!(check(&worlds, &out, &[]), "checked 20 files: 0 violations", "{model}");
        let cells = summary(&out);
        let sr = cells[0].2[3];
        assert!(sr >= floor, "{model} greedy on 20 fresh {agents}-agent worlds at 10 %: SR {sr}, under the floor {floor}");
    }
}

/// A network asked to drive a team wider than its one-hot index refuses
/// before any episode, naming the model, its widest team and the first
/// world it cannot drive; the render command says the same.
#[test]
fn a_network_refuses_a_team_wider_than_it_was_built_for() {
    let instances = shared_benchmarks().join("pico-20x20");
    let model = repo().join("models/cpl-8.safetensors");
    let policy = format!("checkpoint:{}", s(&model));
    let out = tmp("too-wide");
    let err = fails(&["eval", "--policy", &policy, "--instances", s(&instances), "--agents", "16", "--out", s(&out), "--quiet"]);
    assert!(err.contains(s(&model)) && err.contains("at most 8 agents") && err.contains("has 16"), "{err}");
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "nothing written: {err}");
}

/// A model whose sidecar lost its checksum is refused before any episode,
/// saying which field is missing.
#[test]
fn a_model_without_its_checksum_is_refused() {
    let dir = tmp("no-crc");
    let model = dir.join("cpl-8.safetensors");
    std::fs::copy(repo().join("models/cpl-8.safetensors"), &model).unwrap();
    let json = std::fs::read_to_string(repo().join("models/cpl-8.json")).unwrap();
    let mut sidecar: serde_json::Value = serde_json::from_str(&json).unwrap();
    sidecar.as_object_mut().unwrap().remove("weights_crc32");
    std::fs::write(dir.join("cpl-8.json"), serde_json::to_vec(&sidecar).unwrap()).unwrap();
    let policy = format!("checkpoint:{}", s(&model));
    let instances = shared_benchmarks().join("pico-20x20");
    let out = dir.join("out");
    let err = fails(&["eval", "--policy", &policy, "--instances", s(&instances), "--agents", "8", "--out", s(&out), "--quiet"]);
    assert!(err.contains("no weights_crc32") && err.contains("cpl-8.json"), "{err}");
}

/// Evaluates the shipped model on `worlds` into a fresh `tmp(name)` with
/// `extra` flags; returns each result file without its timing line, and
/// the folder.
fn shipped_episodes(worlds: &Path, name: &str, extra: &[&str]) -> (Vec<String>, PathBuf) {
    let policy = format!("checkpoint:{}", s(&repo().join("models/cpl-8.safetensors")));
    let out = tmp(name);
    let mut args = vec!["eval", "--policy", &policy, "--instances", s(worlds), "--out", s(&out), "--quiet"];
    args.extend_from_slice(extra);
    ok(&args);
    let episodes = names_in(&out)
        .iter()
        .filter(|n| n.ends_with(".txt"))
        .map(|n| std::fs::read_to_string(out.join(n)).unwrap().lines().filter(|l| !l.starts_with("comp_time=")).collect::<Vec<_>>().join("\n"))
        .collect();
    (episodes, out)
}

/// `--lstm-reset N` starts the LSTM states afresh every N steps: past the
/// step cap it changes nothing, every step it changes the episodes.
#[test]
fn lstm_reset_changes_only_what_it_reaches() {
    let worlds = tmp("lstm-worlds");
    ok(&["generate", "--size", "20", "--density", "0.1", "--agents", "8", "--count", "12", "--seed", "5", "--out", s(&worlds)]);
    let run = |name: &str, extra: &[&str]| shipped_episodes(&worlds, name, extra).0;
    let plain = run("lstm-plain", &[]);
    assert_eq!(plain.len(), 12);
    assert_eq!(run("lstm-never", &["--lstm-reset", "256"]), plain, "a reset at the cap never happens");
    let every = run("lstm-every", &["--lstm-reset", "1"]);
    assert!(every.iter().zip(&plain).filter(|(a, b)| a != b).count() >= 3, "no memory at all changes episodes");
}

/// An acting rule of the shipped model on 12 crowded worlds (8 agents on an
/// open 8x8, 64 steps): `never` (a threshold past the cap) changes no
/// episode, `every` (a threshold of 1) changes at least 3, `why` says what
/// the rule failed to do, and what it writes passes the independent checker.
fn rule_fires_only_where_it_applies(name: &str, never: &[&str], every: &[&str], why: &str) {
    let worlds = tmp(&format!("{name}-worlds"));
    ok(&["generate", "--size", "8", "--density", "0", "--agents", "8", "--count", "12", "--seed", "5", "--out", s(&worlds)]);
    let run = |tag: &str, extra: &[&str]| {
        shipped_episodes(&worlds, &format!("{name}-{tag}"), &[&["--max-steps", "64"], extra].concat())
    };
    let (plain, _) = run("plain", &[]);
    assert_eq!(plain.len(), 12);
    assert_eq!(run("never", never).0, plain, "{never:?} fired within 64 steps");
    let (changed, out) = run("every", every);
    assert!(changed.iter().zip(&plain).filter(|(a, b)| a != b).count() >= 3, "{every:?}: {why}");
    assert_eq!(check(&worlds, &out, &["--max-steps", "64"]), "checked 12 files: 0 violations");
}

/// `--unstick N`: an agent that another agent has stopped N steps running
/// takes one random legal action. An agent cannot be stopped 64 steps
/// running in 64 steps; stopped once, it acts otherwise (all 12 of these
/// episodes change with the shipped model).
#[test]
fn unstick_fires_only_on_agents_kept_blocked() {
    rule_fires_only_where_it_applies("unstick", &["--unstick", "64"], &["--unstick", "1"], "agents stopped once acted as before");
}

/// `--yield-after N`: an agent on its goal beside an agent off its own, N
/// steps running, steps aside. 64 steps cannot hold 65 such steps; where
/// arrived agents stand in others' way, the episodes change.
#[test]
fn yield_after_fires_only_on_arrived_agents_kept_crowded() {
    rule_fires_only_where_it_applies("yield", &["--yield-after", "65"], &["--yield-after", "1"], "arrived agents did not step aside");
}

/// `--vertex-rule lowest-index`: of two agents asking for one free cell,
/// the lower-indexed one enters. On crowded worlds, where greedy agents
/// meet head-on, the episodes change (10 of these 12 here); the files say
/// the rule, pass the independent checker, and `render --replay` replays
/// them with it, and refuses one whose rule line is taken away.
#[test]
fn lowest_index_first_changes_crowded_episodes_and_is_recorded() {
    let worlds = tmp("vertex-worlds");
    ok(&["generate", "--size", "8", "--density", "0", "--agents", "8", "--count", "12", "--seed", "5", "--out", s(&worlds)]);
    let run = |name: &str, extra: &[&str]| shipped_episodes(&worlds, name, &[&["--max-steps", "64"], extra].concat());
    let (plain, _) = run("vertex-plain", &[]);
    let (first, out) = run("vertex-first", &["--vertex-rule", "lowest-index"]);
    assert_eq!((plain.len(), first.len()), (12, 12));
    assert_eq!(run("vertex-stop-all", &["--vertex-rule", "stop-all"]).0, plain, "stop-all is the default");
    // The rule's own line aside: every file under it has one.
    let moves = |t: &str| t.replace("\nvertex_rule=lowest-index\n", "\n");
    let changed: Vec<usize> = (0..12).filter(|&i| plain[i] != moves(&first[i])).collect();
    assert!(changed.len() >= 3, "only {changed:?} changed");
    assert!(plain.iter().all(|t| !t.contains("vertex_rule=")), "the default rule is not written");
    assert!(first.iter().all(|t| t.contains("\nvertex_rule=lowest-index\n")));
    assert_eq!(check(&worlds, &out, &["--max-steps", "64"]), "checked 12 files: 0 violations");
    let txt: Vec<String> = names_in(&out).into_iter().filter(|n| n.ends_with(".txt")).collect();
    let name = txt[changed[0]].trim_end_matches(".txt").to_string();
    let (map, result) = (worlds.join(format!("{name}.map")), out.join(format!("{name}.txt")));
    let svg = out.join("replayed.svg");
    ok(&["render", "--instance", s(&map), "--result", s(&result), "--out", s(&svg), "--replay"]);
    let text = std::fs::read_to_string(&result).unwrap().replace("vertex_rule=lowest-index\n", "");
    let stripped = out.join("stripped.txt");
    std::fs::write(&stripped, text).unwrap();
    let e = fails(&["render", "--instance", s(&map), "--result", s(&stripped), "--out", s(&svg), "--replay"]);
    assert!(e.contains("the file was not written by this solver"), "{e}");
}

/// The files in `dir`, sorted.
fn names_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    names
}

/// Four valid 3-agent 8x8 worlds `3_0.0_{0..3}` and three bad files beside
/// them: a 4-agent scenario under a 3-agent name, a scenario naming another
/// map, and a scenario with no map. Returns the bad files' names.
fn folder_with_bad_files(inst: &Path) -> [&'static str; 3] {
    ok(&["generate", "--size", "8", "--agents", "3", "--count", "4", "--out", s(inst)]);
    let scratch = tmp(&format!("{}-scratch", inst.file_name().unwrap().to_str().unwrap()));
    // Empty 8x8 maps are all alike, so a 4-agent scenario fits any of them.
    ok(&["generate", "--size", "8", "--agents", "4", "--count", "1", "--out", s(&scratch)]);
    let four = std::fs::read_to_string(scratch.join("4_0.0_0.scen")).unwrap();
    std::fs::write(inst.join("3_0.0_1.scen"), four.replace("4_0.0_0.map", "3_0.0_1.map")).unwrap();
    let two = std::fs::read_to_string(inst.join("3_0.0_2.scen")).unwrap();
    std::fs::write(inst.join("3_0.0_2.scen"), two.replace("3_0.0_2.map", "3_0.0_0.map")).unwrap();
    std::fs::copy(inst.join("3_0.0_0.scen"), inst.join("3_0.0_9.scen")).unwrap();
    ["3_0.0_1.scen", "3_0.0_2.scen", "3_0.0_9.scen"]
}

#[test]
fn eval_names_every_bad_file_and_runs_nothing() {
    let inst = tmp("bad-files");
    let bad = folder_with_bad_files(&inst);
    let out = tmp("bad-files-out");
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out)]);
    assert!(e.contains("3 invalid instance file(s); nothing was evaluated"), "{e}");
    assert!(e.contains("--skip-invalid"), "{e}");
    assert!(e.contains("3_0.0_1.scen: the name says 3 agents, the scenario has 4 rows"), "{e}");
    assert!(e.contains("3_0.0_2.scen:2: the row names map '3_0.0_0.map'"), "{e}");
    assert!(e.contains("paired with '3_0.0_2.map'"), "{e}");
    assert!(e.contains("3_0.0_9.scen has no map beside it"), "{e}");
    for b in bad {
        assert!(e.contains(b), "{b} is not named: {e}");
    }
    assert!(names_in(&out).is_empty(), "nothing is written: {:?}", names_in(&out));
}

#[test]
fn eval_skip_invalid_reports_bad_files_and_runs_the_rest() {
    let inst = tmp("skip-invalid");
    let bad = folder_with_bad_files(&inst);
    let out = tmp("skip-invalid-out");
    let args = ["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out), "--skip-invalid", "--quiet"];
    let run = ok(&args);
    let stderr = String::from_utf8_lossy(&run.stderr);
    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    let csv = std::fs::read_to_string(out.join("skipped.csv")).unwrap();
    assert!(md.contains("Skipped invalid files (--skip-invalid), 3, also in skipped.csv"), "{md}");
    assert_eq!(csv.lines().count(), 4, "a header and one row per bad file: {csv}");
    for b in bad {
        assert!(stderr.contains(b), "stderr does not name {b}: {stderr}");
        assert!(md.lines().any(|l| l.starts_with("- ") && l.contains(b)), "summary.md does not list {b}");
        assert!(csv.lines().any(|l| l.starts_with(&format!("\"{}", s(&inst.join(b))))), "{b} not in {csv}");
    }
    let want = ["3_0.0_0.txt", "3_0.0_3.txt", "skipped.csv", "summary.csv", "summary.md"];
    assert_eq!(names_in(&out), want);
    let cells = summary(&out);
    assert_eq!((cells.len(), cells[0].2[0]), (1, 2.0), "two instances evaluated: {cells:?}");
    // Only the two that ran have results (no --require-all).
    assert_eq!(check(&inst, &out, &[]), "checked 2 files: 0 violations");
    // With nothing valid left there is nothing to run, and it says why.
    let only_bad = tmp("skip-invalid-only-bad");
    std::fs::copy(inst.join("3_0.0_9.scen"), only_bad.join("3_0.0_9.scen")).unwrap();
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&only_bad), "--out", s(&out), "--skip-invalid"]);
    assert!(e.contains("every selected instance in") && e.contains("3_0.0_9.scen has no map beside it"), "{e}");
}

#[test]
fn eval_refuses_a_used_output_folder_unless_told_to_overwrite() {
    let inst = tmp("used-out-inst");
    ok(&["generate", "--size", "8", "--agents", "3", "--count", "3", "--out", s(&inst)]);
    let out = tmp("used-out");
    ok(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out), "--quiet"]);
    std::fs::write(out.join("notes.txt"), "not eval's").unwrap();
    let e = fails(&["eval", "--policy", "greedy", "--instances", s(&inst), "--out", s(&out), "--quiet"]);
    assert!(e.contains(&format!("output folder {} already holds results", s(&out))), "{e}");
    assert!(e.contains("5 files, 3_0.0_0.txt among them") && e.contains("--overwrite"), "{e}");
    assert!(std::fs::read_to_string(out.join("3_0.0_0.txt")).unwrap().contains("solver=pibt"), "left as it was");
    // A smaller second run: the result it no longer writes must not stay.
    for ext in ["map", "scen"] {
        std::fs::remove_file(inst.join(format!("3_0.0_2.{ext}"))).unwrap();
    }
    ok(&["eval", "--policy", "greedy", "--instances", s(&inst), "--out", s(&out), "--quiet", "--overwrite"]);
    assert_eq!(names_in(&out), ["3_0.0_0.txt", "3_0.0_1.txt", "notes.txt", "summary.csv", "summary.md"]);
    assert!(std::fs::read_to_string(out.join("3_0.0_0.txt")).unwrap().contains("solver=greedy"));
    assert_eq!(std::fs::read_to_string(out.join("notes.txt")).unwrap(), "not eval's");
    // A run that fails before evaluating clears nothing, even with --overwrite.
    let bad = "checkpoint:/nonexistent/model.safetensors";
    fails(&["eval", "--policy", bad, "--instances", s(&inst), "--out", s(&out), "--quiet", "--overwrite"]);
    assert_eq!(names_in(&out).len(), 5);
}

#[test]
fn eval_and_generate_flags_are_checked() {
    let inst = tmp("flags-inst");
    ok(&["generate", "--size", "8", "--agents", "3", "--count", "1", "--out", s(&inst)]);
    let out = tmp("flags-out");
    let eval = |extra: &[&str]| {
        let mut args = vec!["eval", "--instances", s(&inst), "--out", s(&out)];
        args.extend_from_slice(extra);
        fails(&args)
    };
    for policy in ["pibt", "greedy", "random"] {
        for eps in ["0.1", "0"] {
            let e = eval(&["--policy", policy, "--epsilon", eps]);
            assert!(e.contains("--epsilon applies only to checkpoint: and guided: policies"), "{policy} {eps}: {e}");
        }
    }
    let net = "checkpoint:models/cpl-8.safetensors";
    let cases: &[(&[&str], &str)] = &[
        (&["--policy", net, "--epsilon", "1.5"], "--epsilon 1.5: expected a number in [0, 1]"),
        (&["--policy", "pibt", "--lstm-reset", "24"], "--lstm-reset applies only to checkpoint: and guided: policies"),
        (&["--policy", net, "--lstm-reset", "0"], "invalid value '0' for '--lstm-reset <N>'"),
        (&["--policy", "greedy", "--unstick", "4"], "--unstick applies only to checkpoint: policies"),
        (&["--policy", net, "--unstick", "0"], "invalid value '0' for '--unstick <N>'"),
        (&["--policy", "greedy", "--yield-after", "4"], "--yield-after applies only to checkpoint: policies"),
        (&["--policy", net, "--yield-after", "0"], "invalid value '0' for '--yield-after <N>'"),
        // A radius without --yield-after: clap names the missing flag.
        (&["--policy", net, "--yield-radius", "2"], "--yield-after <N>"),
        (&["--policy", net, "--yield-after", "4", "--yield-radius", "6"], "invalid value '6' for '--yield-radius <R>'"),
        (&["--policy", "pibt", "--vertex-rule", "first"], "unknown vertex rule 'first': expected stop-all or lowest-index"),
    ];
    for (args, expected) in cases {
        let e = eval(args);
        assert!(e.contains(expected), "{args:?}: {e}");
    }
    let e = eval(&["--policy", "pibt", "--threads", "0"]);
    assert!(e.contains("invalid value '0' for '--threads <THREADS>'") && e.contains("1.."), "{e}");
    let e = eval(&["--policy", "pibt", "--agents", "-3"]);
    assert!(e.contains("invalid value '-3' for '--agents <AGENTS>'"), "{e}");
    let e = fails(&["generate", "--agents", "-3", "--out", s(&out)]);
    assert!(e.contains("invalid value '-3' for '--agents <AGENTS>'"), "{e}");
    assert!(names_in(&out).is_empty());
}

#[test]
fn eval_says_what_is_missing() {
    let out = tmp("missing-out");
    let empty = tmp("missing-empty");
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&empty), "--out", s(&out)]);
    assert!(e.contains(&format!("folder {} holds no .scen files", s(&empty))), "{e}");
    // A scenario without its map, and a map without its scenario.
    let half = tmp("missing-half");
    ok(&["generate", "--size", "8", "--agents", "3", "--count", "2", "--out", s(&half)]);
    std::fs::remove_file(half.join("3_0.0_0.map")).unwrap();
    std::fs::remove_file(half.join("3_0.0_1.scen")).unwrap();
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&half), "--out", s(&out)]);
    let (scen, map) = (half.join("3_0.0_0.scen"), half.join("3_0.0_1.map"));
    assert!(e.contains(&format!("{} has no map beside it (expected {})", s(&scen), s(&half.join("3_0.0_0.map")))));
    assert!(e.contains(&format!("{} has no scenario beside it", s(&map))), "{e}");
    assert!(!e.contains("no instances"), "{e}");
}

#[test]
fn eval_refuses_an_unreachable_goal_before_running() {
    // One agent shut in at (0,0) by the obstacles at (1,0) and (0,1).
    let inst = tmp("walled");
    let mut map = String::from("type octile\nheight 8\nwidth 8\nmap\n.@......\n@.......\n");
    map.push_str(&"........\n".repeat(6));
    std::fs::write(inst.join("1_0.0_0.map"), map).unwrap();
    std::fs::write(inst.join("1_0.0_0.scen"), "version 1\n0\t1_0.0_0.map\t8\t8\t0\t0\t7\t7\t14\n").unwrap();
    let out = tmp("walled-out");
    let e = fails(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out)]);
    let want = "1_0.0_0.scen:2: agent 0 cannot reach its goal: no free path joins start (0,0) to goal (7,7)";
    assert!(e.contains(want), "{e}");
    assert!(names_in(&out).is_empty());
}

#[test]
fn eval_render_draws_the_first_episodes_beside_the_results() {
    let inst = tmp("render-eval-inst");
    ok(&["generate", "--size", "10", "--density", "0.1", "--agents", "3", "--count", "4", "--seed", "2", "--out", s(&inst)]);
    let out = tmp("render-eval");
    ok(&["eval", "--policy", "pibt", "--instances", s(&inst), "--out", s(&out), "--quiet", "--render", "2"]);
    let drawn = names_in(&out.join("render"));
    assert_eq!(drawn.len(), 2, "the first two episodes: {drawn:?}");
    for name in drawn {
        let svg = std::fs::read_to_string(out.join("render").join(&name)).unwrap();
        assert!(name.ends_with(".svg") && svg.contains("<svg") && svg.contains("<animate"), "{name}");
        assert!(out.join(name.replace(".svg", ".txt")).exists(), "{name} is drawn from its result file");
    }
}
