//! What the `cpl-actor` black-box tests share: running the binary, a
//! fresh scratch folder per test, and a path as an argument. Each test
//! binary uses what it needs of it.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// `cpl-actor args`, its output captured.
pub fn actor(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cpl-actor")).args(args).env("RUST_LOG", "warn").output().expect("run cpl-actor")
}

/// `cpl-actor args`, which must succeed.
pub fn ok(args: &[&str]) -> Output {
    let out = actor(args);
    assert!(out.status.success(), "cpl-actor {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// `cpl-actor args`, which must fail; its stderr.
pub fn fails(args: &[&str]) -> String {
    let out = actor(args);
    assert!(!out.status.success(), "cpl-actor {args:?} should have failed");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The workspace root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// An empty folder of this test binary's own, named `name`.
pub fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cpl-actor-{}-{}-{name}", env!("CARGO_CRATE_NAME"), std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

pub fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}
