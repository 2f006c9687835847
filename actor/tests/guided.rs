//! Guided play (`--policy guided:PATH`): the network's preferences inside
//! PIBT's priority inheritance. Black-box tests of the binary, the result
//! files checked by the independent checker (`tools/check_results.py`).

mod support;
#[path = "support/networks.rs"]
mod networks;

use std::path::Path;
use std::process::Command;

use networks::random_network;
use support::{fails, ok, repo, s, tmp};

/// The independent checker's last line; fails on any violation.
fn check(instances: &Path, results: &Path) -> String {
    let out = Command::new("python3")
        .arg(repo().join("tools/check_results.py"))
        .args(["--instances", s(instances), "--results", s(results)])
        .output()
        .expect("python3 is needed for the independent result checker");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "checker found violations:\n{}", &stdout[..stdout.len().min(4000)]);
    stdout.lines().last().unwrap_or_default().to_string()
}

/// `solved=` of a result file.
fn solved(result: &Path) -> bool {
    let text = std::fs::read_to_string(result).unwrap();
    text.lines().any(|l| l == "solved=1")
}

/// Result files of a folder, each without its timing line (`comp_time=`).
fn results_without_timing(dir: &Path) -> Vec<(String, String)> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "txt"))
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            let kept: Vec<&str> = text.lines().filter(|l| !l.starts_with("comp_time=")).collect();
            (p.file_name().unwrap().to_string_lossy().into_owned(), kept.join("\n"))
        })
        .collect();
    files.sort();
    files
}

/// World 54 of the 8-agent validation set at 10 % (`generate --seed 4242`):
/// the shipped network, greedily, leaves two agents standing beside each
/// other for the episode's last 50 steps, each waiting for the other (a
/// standoff; the checker passes the file, it is just unsolved). Guided by
/// the same network, priority inheritance parts them and the world is
/// solved.
#[test]
fn guided_play_solves_a_world_where_the_greedy_network_keeps_a_standoff() {
    let all = tmp("standoff-all");
    ok(&["generate", "--agents", "8", "--density", "0.1", "--count", "100", "--seed", "4242", "--out", s(&all)]);
    let world = tmp("standoff-world");
    for ext in ["map", "scen"] {
        std::fs::copy(all.join(format!("8_0.1_54.{ext}")), world.join(format!("8_0.1_54.{ext}"))).unwrap();
    }
    let model = s(&repo().join("models/cpl-8.safetensors")).to_string();
    let (greedy, guided) = (tmp("standoff-greedy"), tmp("standoff-guided"));
    ok(&["eval", "--policy", &format!("checkpoint:{model}"), "--instances", s(&world), "--out", s(&greedy), "--quiet"]);
    ok(&["eval", "--policy", &format!("guided:{model}"), "--instances", s(&world), "--out", s(&guided), "--quiet"]);
    assert_eq!(check(&world, &greedy), "checked 1 files: 0 violations");
    assert_eq!(check(&world, &guided), "checked 1 files: 0 violations");
    assert!(!solved(&greedy.join("8_0.1_54.txt")), "the greedy network solved the standoff world");
    assert!(solved(&guided.join("8_0.1_54.txt")), "guided play did not solve the standoff world");
}

/// Guided play never makes a vertex or swap conflict, at every team size
/// (the shipped networks at 8 and 16 agents, random ones of the same shape
/// at 32 and 64), on 400 generated worlds at 0-30 %: the checker finds no
/// violation and every agent collision count is 0. The same seed gives the
/// same result files, bit for bit but the timing line.
#[test]
fn guided_play_is_conflict_free_at_every_team_size_and_repeatable() {
    let nets = tmp("conflict-nets");
    let teams = [
        ("8", repo().join("models/cpl-8.safetensors")),
        ("16", repo().join("models/cpl-16.safetensors")),
        ("32", random_network(&nets, 32)),
        ("64", random_network(&nets, 64)),
    ];
    for (agents, model) in &teams {
        let worlds = tmp(&format!("conflict-worlds-{agents}"));
        for density in ["0", "0.1", "0.2", "0.3"] {
            // Fewer of the 64-agent worlds: a random network rarely solves
            // one, so each runs to the 256-step cap.
            let count = if *agents == "64" { "10" } else { "25" };
            ok(&["generate", "--agents", agents, "--density", density, "--count", count, "--seed", "9090", "--out", s(&worlds)]);
        }
        let policy = format!("guided:{}", s(model));
        let (a, b) = (tmp(&format!("conflict-{agents}-a")), tmp(&format!("conflict-{agents}-b")));
        for out in [&a, &b] {
            ok(&["eval", "--policy", &policy, "--instances", s(&worlds), "--seed", "3", "--out", s(out), "--quiet"]);
        }
        let files = std::fs::read_dir(&worlds).unwrap().count() / 2;
        assert_eq!(check(&worlds, &a), format!("checked {files} files: 0 violations"), "{agents} agents");
        let results = results_without_timing(&a);
        for (name, text) in &results {
            assert!(text.lines().any(|l| l == "ca=0"), "{agents} agents, {name}: agents collided:\n{text}");
        }
        assert_eq!(results, results_without_timing(&b), "{agents} agents: the same seed gave other result files");
    }
}

/// A guided policy (guided play or guided LaCAM) whose network is narrower
/// than the team is refused before any episode with the greedy policy's
/// words: the model, its widest team and the world it cannot drive.
#[test]
fn a_guided_network_refuses_a_team_wider_than_it_was_built_for() {
    let worlds = tmp("guided-too-wide-worlds");
    ok(&["generate", "--agents", "16", "--density", "0.1", "--count", "2", "--seed", "1", "--out", s(&worlds)]);
    let model = repo().join("models/cpl-8.safetensors");
    for kind in ["guided", "guided-lacam"] {
        let out = tmp(&format!("{kind}-too-wide"));
        let policy = format!("{kind}:{}", s(&model));
        let err = fails(&["eval", "--policy", &policy, "--instances", s(&worlds), "--out", s(&out), "--quiet"]);
        assert!(err.contains(s(&model)) && err.contains("at most 8 agents") && err.contains("has 16"), "{err}");
        assert_eq!(std::fs::read_dir(&out).unwrap().count(), 0, "nothing written: {err}");
    }
}

/// The guide orders are checked, and `--guide` applies only to guided play.
#[test]
fn guide_flags_are_checked() {
    let worlds = tmp("guide-flags-worlds");
    ok(&["generate", "--agents", "2", "--density", "0", "--count", "1", "--seed", "1", "--out", s(&worlds)]);
    let model = s(&repo().join("models/cpl-8.safetensors")).to_string();
    let run = |policy: &str, guide: &str| {
        let out = tmp("guide-flags");
        fails(&["eval", "--policy", policy, "--guide", guide, "--instances", s(&worlds), "--out", s(&out), "--quiet"])
    };
    let err = run(&format!("guided:{model}"), "best");
    assert!(err.contains("unknown guide order 'best'"), "{err}");
    let err = run(&format!("guided:{model}"), "margin=-2");
    assert!(err.contains("'-2' is not a finite number >= 0"), "{err}");
    let err = run("pibt", "q");
    assert!(err.contains("--guide applies only to guided: and guided-lacam: policies"), "{err}");
}

/// Guided LaCAM (`guided-lacam:PATH`, the network's preferences inside
/// LaCAM's configuration generator): on 80 generated worlds a team size
/// (the shipped 8- and 16-agent networks) it solves nearly every world
/// plain LaCAM solves, with no conflict the checker can find, and the same
/// seed gives the same result files.
#[test]
fn guided_lacam_solves_about_what_lacam_solves_without_conflicts_and_repeatably() {
    for (agents, model) in [("8", "models/cpl-8.safetensors"), ("16", "models/cpl-16.safetensors")] {
        let worlds = tmp(&format!("gl-worlds-{agents}"));
        for density in ["0", "0.1", "0.2", "0.3"] {
            ok(&["generate", "--agents", agents, "--density", density, "--count", "20", "--seed", "9191", "--out", s(&worlds)]);
        }
        let policy = format!("guided-lacam:{}", s(&repo().join(model)));
        let (lacam, a, b) = (tmp(&format!("gl-lacam-{agents}")), tmp(&format!("gl-{agents}-a")), tmp(&format!("gl-{agents}-b")));
        // A budget no search here comes near, so no result depends on how
        // busy the machine is (a world cut off by the clock would).
        let budget = ["--time-budget", "60"];
        ok(&[&["eval", "--policy", "lacam", "--instances", s(&worlds), "--seed", "3", "--out", s(&lacam), "--quiet"], &budget[..]].concat());
        for out in [&a, &b] {
            ok(&[&["eval", "--policy", &policy, "--instances", s(&worlds), "--seed", "3", "--out", s(out), "--quiet"], &budget[..]].concat());
        }
        assert_eq!(check(&worlds, &a), "checked 80 files: 0 violations", "{agents} agents");
        // A forward pass costs what thousands of PIBT orders do, so within
        // one budget a hard world LaCAM solves late may be left unsolved
        // (docs/baselines.md); more than two would be a regression.
        let count = |dir: &Path| results_without_timing(dir).iter().filter(|(name, _)| solved(&dir.join(name))).count();
        let (by_lacam, by_guided) = (count(&lacam), count(&a));
        assert!(by_guided + 2 >= by_lacam, "{agents} agents: guided-lacam solved {by_guided}, lacam {by_lacam}");
        assert_eq!(results_without_timing(&a), results_without_timing(&b), "{agents} agents: the same seed gave other result files");
    }
}
