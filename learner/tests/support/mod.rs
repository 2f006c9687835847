//! What the `cpl-learner` black-box tests share: a fresh scratch folder per
//! test, and a config of tiny worlds; [`procs`], the learner and its actors
//! as processes. Each test binary uses what it needs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// An empty folder of this test binary's own, named `name`.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cpl-learner-{}-{}-{name}", env!("CARGO_CRATE_NAME"), std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A config of tiny worlds written to `d/name`, with these lines in its
/// `[curriculum]` and `[run]` tables; and its run folder, `d/run`.
pub fn tiny_config(d: &Path, name: &str, curriculum: &str, run: &str) -> (PathBuf, PathBuf) {
    let (cfg, out) = (d.join(name), d.join("run"));
    let text = format!(
        "[env]\nsize = 8\nagents = 2\nmax_steps = 16\n[replay]\nbatch = 4\nseq_len = 4\nburn_in = 2\nwarmup_steps = 20\n\
         [curriculum]\n{curriculum}\n[run]\nout_dir = {out:?}\n{run}\n"
    );
    std::fs::write(&cfg, text).unwrap();
    (cfg, out)
}

/// What the real-process tests (`processes`, `fan_in`) share.
pub mod procs;
