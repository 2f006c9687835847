//! The cpl actor side: instance generation, policies and the evaluation
//! harness. The `cpl-actor` binary is a thin layer over this crate.
//!
//! # Layout
//!
//! - [`policy`]: the [`policy::Policy`] trait, the rule-based policies
//!   (random legal moves, independent greedy, PIBT) and the learned one.
//! - [`acting`]: the acting loop that feeds a learner with episodes.
//! - [`serve`]: `cpl-actor run`, one actor process playing for a learner.
//! - [`cli`]: the `cpl-actor` command line.
//! - [`rollout`]: one episode of a policy on an instance, with its trajectory.
//! - [`instances`]: finding `{agents}_{density}_{id}` instance pairs on disk.
//! - [`generate`]: writing seeded random instances as MovingAI files.
//! - [`eval`]: evaluating a policy over instances in parallel.
//! - [`result`]: per-instance result files in LaCAM's format.
//! - [`summary`]: Table II-style summaries, with a reference solver beside.
//! - [`render`]: `cpl-actor render`, one episode as an animated SVG and PNG stills.

pub mod acting;
pub mod cli;
pub mod eval;
pub mod generate;
pub mod instances;
pub mod policy;
pub mod render;
pub mod result;
pub mod rollout;
pub mod serve;
pub mod summary;
