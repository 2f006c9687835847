//! Black-box tests of the `cpl-learner` binary: config refusals, a tiny
//! run end to end, and resuming it.

mod support;

use std::process::{Command, Output};

use support::{tiny_config, tmp};

fn learner(args: &[&str]) -> Output {
    learner_logging("warn", args)
}

/// `cpl-learner ARGS` with `RUST_LOG=level`, for the tests that read its log.
fn learner_logging(level: &str, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cpl-learner")).args(args).env("RUST_LOG", level).output().unwrap()
}


fn stderr_of(args: &[&str]) -> String {
    let out = learner(args);
    assert!(!out.status.success(), "cpl-learner {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}


/// A field of the learner state in `out`'s checkpoint sidecar.
fn progress(out: &std::path::Path, field: &str) -> serde_json::Value {
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    s["learner"]["progress"][field].clone()
}

#[test]
fn bad_configs_are_refused_with_the_field_named() {
    let d = tmp("bad");
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let e = stderr_of(&["train", "--config", &write("a.toml", "[train]\nlearning_rate = 0.1\n")]);
    assert!(e.contains("a.toml") && e.contains("unknown field `learning_rate`"), "{e}");
    let e = stderr_of(&["train", "--config", &write("b.toml", "[env]\nfov = 10\n")]);
    assert!(e.contains("env.fov = 10"), "{e}");
    let e = stderr_of(&["train", "--config", &write("c.toml", "[env\nsize = 3\n")]);
    assert!(e.contains("c.toml"), "{e}");
    let e = stderr_of(&["train", "--config", "/nonexistent/x.toml"]);
    assert!(e.contains("cannot read /nonexistent/x.toml"), "{e}");
    let e = stderr_of(&["train", "--set", "train.n_step=2", "--set", "train.nstep=2"]);
    assert!(e.contains("--set train.nstep=2: ") && e.contains("unknown field `nstep`"), "{e}");
    let e = stderr_of(&["serve", "--set", "train.n_step=0"]);
    assert!(e.contains("train.n_step = 0: expected 1 to 8"), "{e}");
    // A limit no episode of the run fits under: refused up front, not every episode later.
    let e = stderr_of(&["serve", "--set", "transport.max_episode_bytes=0"]);
    assert!(e.contains("transport.max_episode_bytes = 0: expected at least 19947"), "{e}");
}

#[test]
fn default_config_prints_valid_toml() {
    let out = learner(&["default-config"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    let d = tmp("default");
    let p = d.join("default.toml");
    std::fs::write(&p, &text).unwrap();
    assert!(text.contains("[curriculum]") && text.contains("gamma = 0.95"), "{text}");
    // It parses back (the run itself is not started: only validation).
    let e = stderr_of(&["train", "--config", p.to_str().unwrap(), "--time-limit", "1", "--out", "/proc/cpl-no"]);
    assert!(e.contains("creating /proc/cpl-no"), "{e}");
}

#[test]
fn a_tiny_run_checkpoints_and_resumes() {
    let d = tmp("tiny");
    let (cfg, out) = tiny_config(&d, "tiny.toml", "stage1_episodes = 6\nstage2_episodes = 4\nstage3_episodes = 4", "");
    let o = learner(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(sidecar["stage"], 3);
    let episodes = sidecar["learner"]["progress"]["episodes"].as_u64().unwrap();
    assert!(episodes >= 14, "{sidecar}");
    assert!(std::fs::read_to_string(out.join("curve.csv")).unwrap().starts_with("episodes,stage,updates"));
    for stage in 1..=3 {
        assert!(out.join(format!("stage{stage}.safetensors")).exists(), "every stage's network is kept, the last too");
    }
    // Resuming a finished run does nothing more and keeps the counters.
    let o = learner(&["train", "--config", cfg.to_str().unwrap(), "--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let episodes_of = || progress(&out, "episodes").as_u64().unwrap();
    assert_eq!(episodes_of(), episodes);
    // The same folder again without --resume is refused, saying what to do.
    let e = stderr_of(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(e.contains("already holds a run") && e.contains("--resume") && e.contains("--fresh"), "{e}");
    // A config that changes what the run learns is refused on resume, with
    // every differing key; a longer budget is applied, and said.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let changed = d.join("changed.toml");
    std::fs::write(&changed, text.replace("agents = 2", "agents = 3").replace("burn_in = 2", "burn_in = 1")).unwrap();
    let e = stderr_of(&["train", "--config", changed.to_str().unwrap(), "--resume"]);
    assert!(e.contains("env.agents 2 -> 3") && e.contains("replay.burn_in 2 -> 1"), "{e}");
    let longer = d.join("longer.toml");
    std::fs::write(&longer, text.replace("stage3_episodes = 4", "stage3_episodes = 8")).unwrap();
    let o = learner_logging("info", &["train", "--config", longer.to_str().unwrap(), "--resume"]);
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{log}");
    assert!(log.contains("changed budget") && log.contains("curriculum.stage3_episodes 4 -> 8"), "{log}");
    assert!(episodes_of() >= episodes + 4, "the finished run went on into its longer stage 3");
    // --fresh starts over: the old curve is gone, not appended to.
    let o = learner(&["train", "--config", cfg.to_str().unwrap(), "--fresh"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let curve = std::fs::read_to_string(out.join("curve.csv")).unwrap();
    let rows: Vec<u64> = curve.lines().skip(1).map(|l| l.split(',').next().unwrap().parse().unwrap()).collect();
    assert!(curve.matches("episodes,stage").count() == 1 && rows.windows(2).all(|w| w[0] < w[1]), "a fresh curve: {curve}");
    assert!(episodes_of() < episodes + 4, "counted from zero again, not from the longer run's {}", episodes + 4);
    // --branch takes what a plain resume refuses, says so and keeps it as
    // the run's config; it still refuses the networks' shapes.
    let burn_in = d.join("burn_in.toml");
    std::fs::write(&burn_in, text.replace("burn_in = 2", "burn_in = 1")).unwrap();
    let e = stderr_of(&["train", "--config", changed.to_str().unwrap(), "--resume", "--branch"]);
    assert!(e.contains("--branch cannot change env.agents 2 -> 3") && !e.contains("burn_in"), "{e}");
    let o = learner(&["train", "--config", burn_in.to_str().unwrap(), "--resume", "--branch"]);
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && log.contains("branching") && log.contains("replay.burn_in 2 -> 1"), "{log}");
    let o = learner(&["train", "--config", burn_in.to_str().unwrap(), "--resume"]);
    assert!(o.status.success(), "the branch's config is the run's now: {}", String::from_utf8_lossy(&o.stderr));
    let e = stderr_of(&["train", "--config", cfg.to_str().unwrap(), "--out", d.join("empty").to_str().unwrap(), "--resume", "--branch"]);
    assert!(e.contains("holds no checkpoint to branch from"), "{e}");
}

/// The heuristic channels and vector entries and the dueling heads reach the
/// actors (which render the channels for the network's eight input channels
/// and its longer vector), the replay and the trainer, and the kept networks
/// say so in their sidecars; the progress reward is kept in the checkpoint's
/// config.
#[test]
fn a_tiny_run_with_heuristic_channels_and_dueling_heads_plays_trains_and_keeps_them() {
    let d = tmp("heuristic");
    let (cfg, out) = tiny_config(&d, "tiny.toml", "stage1_episodes = 6\nstage2_episodes = 4\nlast_stage = 2", "");
    let switches = [
        ["--set", "env.heuristic_channels=true"],
        ["--set", "env.heuristic_vector=true"],
        ["--set", "model.dueling=true"],
        ["--set", "train.progress_reward=0.3"],
    ]
    .concat();
    let o = learner(&[&["train", "--config", cfg.to_str().unwrap()][..], &switches].concat());
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for file in ["checkpoint.json", "stage1.json", "stage2.json"] {
        let sidecar: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join(file)).unwrap()).unwrap();
        assert_eq!(sidecar["heuristic_channels"], true, "{file}");
        assert_eq!(sidecar["heuristic_vector"], true, "{file}");
        assert_eq!(sidecar["model"]["dueling"], true, "{file}");
    }
    let checkpoint: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert!(checkpoint["learner"]["config"].as_str().unwrap().contains("progress_reward = 0.3"), "{checkpoint}");
    assert!(progress(&out, "updates").as_u64().unwrap() > 0, "the trainer ran on the wider windows");
}

/// A branch may add the `stopped` vector entry to a network trained without
/// it (a zero column in the first layer), trains on with it and keeps it in
/// the sidecar; it cannot take the entry away again.
#[test]
fn a_branch_adds_the_stopped_entry_and_cannot_take_it_away() {
    let d = tmp("stopped");
    let (cfg, out) = tiny_config(&d, "tiny.toml", "stage1_episodes = 6\nstage2_episodes = 4\nlast_stage = 2", "");
    let o = learner(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let updates = progress(&out, "updates").as_u64().unwrap();
    let on = ["--set", "env.stopped_vector=true", "--set", "curriculum.stage2_episodes=8"];
    let branch = ["train", "--config", cfg.to_str().unwrap(), "--resume", "--branch"];
    let o = learner_logging("info", &[&branch[..], &on].concat());
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && log.contains("gains the stopped entry") && log.contains("tensors=4"), "{log}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(sidecar["stopped_vector"], true, "{sidecar}");
    assert!(progress(&out, "updates").as_u64().unwrap() > updates, "the trainer ran on the wider vector");
    let off = ["--set", "env.stopped_vector=false", "--set", "curriculum.stage2_episodes=12"];
    let e = stderr_of(&[&branch[..], &off].concat());
    assert!(e.contains("--branch cannot change env.stopped_vector true -> false"), "{e}");
}

#[test]
fn the_time_limit_counts_this_invocation_and_the_config_the_run() {
    let d = tmp("limit");
    let (cfg, out) = tiny_config(&d, "long.toml", "stage1_episodes = 1000000", "time_limit_secs = 0\nfinal_eval_worlds = 0");
    let seconds = || progress(&out, "seconds").as_f64().unwrap();
    let run = |args: &[&str]| {
        let o = learner_logging("info", &[&["train", "--config", cfg.to_str().unwrap()][..], args].concat());
        let log = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "{log}");
        log
    };
    let log = run(&["--time-limit", "2"]);
    assert!(log.contains("this invocation's 2 s"), "{log}");
    let first = seconds();
    assert!(first >= 2.0, "{first}");
    // Resumed, the run already has more than 2 s behind it, and still gets
    // 2 s more: the flag is this invocation's.
    let log = run(&["--resume", "--time-limit", "2"]);
    assert!(log.contains("this invocation 0:00:02"), "the banner says both limits: {log}");
    assert!(seconds() >= first + 1.5, "{} after {first}", seconds());
    // The config's limit is the run's total over its sessions.
    std::fs::write(&cfg, std::fs::read_to_string(&cfg).unwrap().replace("time_limit_secs = 0", "time_limit_secs = 1")).unwrap();
    let log = run(&["--resume"]);
    assert!(log.contains("the run's total of 1 s"), "{log}");
}

#[test]
fn sigterm_stops_the_run_with_a_checkpoint() {
    let d = tmp("sigterm");
    let (cfg, out) = tiny_config(&d, "long.toml", "stage1_episodes = 1000000", "checkpoint_every = 1000000");
    let mut child = Command::new(env!("CARGO_BIN_EXE_cpl-learner"))
        .args(["train", "--config", cfg.to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();
    // Wait until it is training (its output directory exists), then stop it
    // the way docker and systemd do.
    let start = std::time::Instant::now();
    while !out.exists() && start.elapsed() < std::time::Duration::from_secs(60) {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let status = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(status.success());
    let status = child.wait().unwrap();
    assert!(status.success(), "a stopped run exits cleanly: {status:?}");
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(sidecar["stage"], 1, "{sidecar}");
}

/// A printing command whose reader has gone (`cpl-learner stats | head`)
/// ends quietly, as other Unix tools do, instead of panicking on the
/// broken pipe.
#[test]
fn a_printing_command_ends_quietly_on_a_closed_pipe() {
    use std::os::unix::process::ExitStatusExt;
    let d = tmp("pipe");
    for args in [vec!["default-config"], vec!["log", "--run", d.to_str().unwrap()]] {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_cpl-learner"))
            .args(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // The reader goes away before the command has printed a line.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked") && out.status.code() != Some(101), "{args:?}: {:?}\n{err}", out.status);
        assert!(out.status.success() || out.status.signal() == Some(libc::SIGPIPE) || !err.is_empty(), "{args:?}: {:?}", out.status);
    }
}
