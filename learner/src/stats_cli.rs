//! `cpl-learner stats`: a learner's stats as a readable table.

use anyhow::Result;

pub fn print(_addr: &str, _watch: bool) -> Result<()> {
    anyhow::bail!("not wired yet")
}
