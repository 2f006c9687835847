//! The networks: the agent network every agent shares, the QMIX mixer of
//! curriculum 3, and the optimizer, on candle, CPU first.
//!
//! # Layout
//!
//! - [`conv`]: [`Conv2d`], convolution as tiled im2col + gemm with an
//!   explicit backward pass (candle's CPU `conv2d` is about 10x slower).
//! - [`pool`]: 2x2 max-pooling with a backward pass that is right for odd
//!   sides.
//! - [`stack`]: [`ConvStack`], convolution and pooling layers described by
//!   a list of [`Layer`]s in config.
//! - [`lstm`]: an LSTM's recurrence over a batch of sequences as one op
//!   with its own backward pass.
//! - [`agent`]: [`AgentNet`], PRIMAL's network: conv trunk, a linear layer
//!   over the flattened features and the vector input, an LSTM, Q-values.
//! - [`mixer`]: [`Mixer`], QMIX's monotonic mixing network with
//!   hypernetworks that read the global state.
//! - [`init`]: [`seeded`], a `VarBuilder` whose initial values follow a
//!   seed (candle's CPU RNG cannot be seeded).
//! - [`optim`]: [`Adam`] with state that a checkpoint can save, and
//!   [`clip_grad_norm`].
//!
//! Inside the networks images are channels-last, `[N, H, W, C]`; the
//! public inputs are `[N, C, H, W]` as [`crate::obs`] renders them.
//! Weights are named by path (`agent.conv1.weight`, `agent.lstm.weight_ih`,
//! `mixer.w1.weight`, ...), so a checkpoint is a readable safetensors file.

pub mod agent;
pub mod conv;
pub mod init;
pub mod lstm;
pub mod mixer;
pub mod optim;
pub mod pool;
pub mod stack;

pub use agent::{ACTIONS, AgentNet, AgentNetConfig, LstmState, Recurrence};
pub use conv::{Conv2d, ConvImpl};
pub use init::seeded;
pub use mixer::{Mixer, MixerConfig, Readout, Trunks};
pub use optim::{Adam, AdamConfig, clip_grad_norm};
pub use pool::max_pool_2x2;
pub use stack::{ConvStack, Layer, Padding};

/// The sources that define [`AgentNetConfig`] and [`MixerConfig`], for a
/// config printer that shows each setting's `///` doc comment above it
/// (`cpl-learner default-config`), so the docs are written once, here.
pub const CONFIG_SOURCES: [&str; 2] = [include_str!("agent.rs"), include_str!("mixer.rs")];

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, Layout, Result};

/// Makes candle run its element-wise work on the calling thread unless the
/// user chose otherwise. candle's own spinning thread pool competes with
/// rayon's (which the convolution and matmuls use) for the cores: measured,
/// one training step took 461 ms instead of 242 ms with both at 2 threads.
/// Call first thing in `main`, before any thread starts.
pub fn single_threaded_candle_pool() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called at the start of `main`, before any other thread
        // exists that could read the environment concurrently.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}

/// Keeps freed memory in the process for the next allocation, instead of
/// glibc's default of handing large blocks back to the kernel. A training
/// step frees and reallocates the same few megabytes of activations and
/// gradients every time; with the defaults each came back as fresh pages,
/// and perf put about 15 % of the step in page faults, page clearing and
/// TLB shootdowns. Measured back to back in one process (the `nets`
/// bench's "(a0)" row against "(a)"): see docs/learning.md, "Speed". Call
/// first thing in `main`; does nothing off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; called before other
    // threads allocate.
    unsafe {
        // Blocks up to 32 MB (glibc's ceiling for this) come from the heap,
        // and the heap is not trimmed below 1 GB of free space.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

/// What is wrong with a network config.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NetsError {
    #[error("network input of {height}x{width}x{channels} is empty")]
    EmptyInput { height: usize, width: usize, channels: usize },
    #[error("layer {index}: {reason}")]
    Layer { index: usize, reason: String },
    #[error("{field} must be at least 1, got 0")]
    Zero { field: &'static str },
}

/// `dst [m, n] (+)= lhs [m, k] @ rhs [k, n]`, single-threaded, each matrix
/// given as (data, row stride, column stride) and `dst` with a column
/// stride of one. Panics if a matrix does not fit its slice (the callers'
/// shapes are checked before).
#[allow(clippy::too_many_arguments)]
fn gemm_f32(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
) {
    if m == 0 || n == 0 {
        return;
    }
    let fits = |len: usize, rows: usize, cols: usize, rs: usize, cs: usize| {
        rows == 0 || cols == 0 || (rows - 1) * rs + (cols - 1) * cs < len
    };
    assert!(fits(dst.len(), m, n, dst_rs, 1) && fits(lhs.0.len(), m, k, lhs.1, lhs.2) && fits(rhs.0.len(), k, n, rhs.1, rhs.2));
    // SAFETY: every index gemm reads or writes is inside its slice (checked
    // above), and `dst` is a unique borrow, so it aliases neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            lhs.0.as_ptr(),
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0.as_ptr(),
            rhs.2 as isize,
            rhs.1 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// The f32 data of a contiguous tensor's storage, or an error naming `op`.
fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(data) => data,
        other => candle_core::bail!("{op}: only f32 is supported, got {:?}", other.dtype()),
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: expected a contiguous tensor"),
    }
}
