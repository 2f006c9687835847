//! Black-box tests of the `cpl-learner` binary: config refusals, a tiny
//! run end to end, and resuming it.

use std::path::PathBuf;
use std::process::{Command, Output};

fn learner(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cpl-learner")).args(args).env("RUST_LOG", "warn").output().unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cpl-learner-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn stderr_of(args: &[&str]) -> String {
    let out = learner(args);
    assert!(!out.status.success(), "cpl-learner {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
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
    let e = stderr_of(&["train", "--config", p.to_str().unwrap(), "--time-limit", "0", "--out", "/proc/cpl-no"]);
    assert!(e.contains("creating /proc/cpl-no"), "{e}");
}

#[test]
fn a_tiny_run_checkpoints_and_resumes() {
    let d = tmp("tiny");
    let cfg = d.join("tiny.toml");
    let out = d.join("run");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nsize = 8\nagents = 2\nmax_steps = 16\n[replay]\nbatch = 4\nseq_len = 4\nburn_in = 2\nwarmup_steps = 20\n\
             [curriculum]\nstage1_episodes = 6\nstage2_episodes = 4\nstage3_episodes = 4\n[run]\nout_dir = {:?}\n",
            out
        ),
    )
    .unwrap();
    let o = learner(&["train", "--config", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(sidecar["stage"], 3);
    let episodes = sidecar["learner"]["progress"]["episodes"].as_u64().unwrap();
    assert!(episodes >= 14, "{sidecar}");
    assert!(std::fs::read_to_string(out.join("curve.csv")).unwrap().starts_with("episodes,stage,updates"));
    // Resuming a finished run does nothing more and keeps the counters.
    let o = learner(&["train", "--config", cfg.to_str().unwrap(), "--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let again: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("checkpoint.json")).unwrap()).unwrap();
    assert_eq!(again["learner"]["progress"]["episodes"].as_u64().unwrap(), episodes);
}

#[test]
fn sigterm_stops_the_run_with_a_checkpoint() {
    let d = tmp("sigterm");
    let cfg = d.join("long.toml");
    let out = d.join("run");
    std::fs::write(
        &cfg,
        format!(
            "[env]\nsize = 8\nagents = 2\nmax_steps = 16\n[replay]\nbatch = 4\nseq_len = 4\nburn_in = 2\nwarmup_steps = 20\n\
             [curriculum]\nstage1_episodes = 1000000\n[run]\nout_dir = {:?}\ncheckpoint_every = 1000000\n",
            out
        ),
    )
    .unwrap();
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
