//! Where the shared MAPF benchmark set is, for the tests of every crate
//! (each includes this file with `#[path]`), so they all look in one place
//! and all fail loudly when it is missing rather than pass without it.

use std::path::{Path, PathBuf};

/// The shared benchmark set: `CPL_BENCHMARKS`, or `../shared/benchmarks`
/// beside the checkout. Panics, saying where it looked, when it is absent.
pub fn shared_benchmarks() -> PathBuf {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("a crate sits inside the workspace");
    let dir =
        std::env::var_os("CPL_BENCHMARKS").map(PathBuf::from).unwrap_or_else(|| repo.join("../shared/benchmarks"));
    assert!(
        dir.join("pico-20x20").is_dir(),
        "the shared benchmark set is not at {} (set CPL_BENCHMARKS to its folder)",
        dir.display()
    );
    dir
}
