//! Network timings on the CPU: the learner's training step and the actor's
//! batched inference step, with this crate's im2col convolution and with
//! candle's own `conv2d` as the baseline, in one process.
//!
//! `RAYON_NUM_THREADS=2 cargo bench -p cpl-common --bench nets [-- FILTER]`
//! (candle's matmul and this crate's convolution both run on rayon's
//! global pool and read that variable). `CANDLE_NUM_THREADS` defaults to 1
//! here: candle's element-wise ops otherwise use its own spinning thread
//! pool, which fights rayon's for the two cores (train step 461 ms against
//! 242 ms, measured). Each row is the median of at
//! least 11 timed rounds after 2 warm-up rounds.

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use cpl_common::nets::{
    ACTIONS, Adam, AdamConfig, AgentNet, AgentNetConfig, Conv2d, ConvImpl, Recurrence, clip_grad_norm,
};
use cpl_common::obs::{OBS_CHANNELS, ObsLayout};

const BATCH: usize = 32;
const SEQ: usize = 16;
const AGENTS: usize = 64;
const ROUNDS: usize = 11;
const WARMUP: usize = 2;

struct Row {
    name: String,
    times_ms: Vec<f64>,
}

/// Whether a row named `name` runs: yes unless the command line names a
/// filter that it does not contain (`cargo bench --bench nets -- "(a)"`).
fn selected(name: &str) -> bool {
    std::env::args().skip(1).find(|a| !a.starts_with("--")).is_none_or(|f| name.contains(&f))
}

/// Times `f` if [`selected`].
fn time(name: &str, rounds: usize, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<Option<Row>> {
    if !selected(name) {
        return Ok(None);
    }
    for _ in 0..WARMUP {
        f()?;
    }
    let mut times_ms = Vec::with_capacity(rounds);
    for _ in 0..rounds {
        let start = Instant::now();
        f()?;
        times_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times_ms.sort_by(f64::total_cmp);
    eprintln!("  {name}: median {:.1} ms", times_ms[times_ms.len() / 2]);
    Ok(Some(Row { name: name.to_string(), times_ms }))
}

/// Times `a` and `b` in alternation, one round each in turn, so that both
/// see the same machine: on a shared machine the speed drifts by tens of
/// percent within a minute, more than many differences worth measuring.
fn time_pair(
    names: [&str; 2],
    rounds: usize,
    mut a: impl FnMut() -> candle_core::Result<()>,
    mut b: impl FnMut() -> candle_core::Result<()>,
) -> candle_core::Result<[Option<Row>; 2]> {
    if !names.iter().any(|n| selected(n)) {
        return Ok([None, None]);
    }
    let mut times = [Vec::with_capacity(rounds), Vec::with_capacity(rounds)];
    for round in 0..WARMUP + rounds {
        for (side, f) in [&mut a as &mut dyn FnMut() -> candle_core::Result<()>, &mut b].into_iter().enumerate() {
            let start = Instant::now();
            f()?;
            if round >= WARMUP {
                times[side].push(start.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    let [ta, tb] = times.map(|mut t| {
        t.sort_by(f64::total_cmp);
        t
    });
    Ok([Some(Row { name: names[0].into(), times_ms: ta }), Some(Row { name: names[1].into(), times_ms: tb })])
}

/// Inputs of a training step: binary windows like the observation's,
/// vectors, chosen actions and TD targets.
struct Batch {
    windows: Tensor,
    vectors: Tensor,
    actions: Tensor,
    targets: Tensor,
}

fn batch(rows: usize, layout: ObsLayout, dev: &Device) -> candle_core::Result<Batch> {
    let windows =
        Tensor::rand(0f32, 1.0, (rows, layout.channels(), layout.fov, layout.fov), dev)?.ge(0.8)?.to_dtype(DType::F32)?;
    let vectors = Tensor::randn(0f32, 1.0, (rows, layout.vector_len()), dev)?;
    let actions = Tensor::rand(0f32, ACTIONS as f32, rows, dev)?.floor()?.to_dtype(DType::U32)?;
    let targets = Tensor::randn(0f32, 1.0, rows, dev)?;
    let (actions, targets) = if rows == BATCH * SEQ {
        (actions.reshape((BATCH, SEQ))?, targets.reshape((BATCH, SEQ))?)
    } else {
        (actions, targets)
    };
    Ok(Batch { windows, vectors, actions, targets })
}

struct Learner {
    net: AgentNet,
    adam: Adam,
}

impl Learner {
    fn new(cfg: &AgentNetConfig, layout: ObsLayout, dev: &Device) -> candle_core::Result<Learner> {
        let vm = VarMap::new();
        let net = AgentNet::new(VarBuilder::from_varmap(&vm, DType::F32, dev).pp("agent"), cfg, layout)?;
        let adam = Adam::from_varmap(&vm, AdamConfig::default())?;
        Ok(Learner { net, adam })
    }

    /// The TD-style loss: mean squared error of the chosen actions' Q.
    fn loss(&self, b: &Batch) -> candle_core::Result<Tensor> {
        let state = self.net.initial_state(BATCH, b.windows.device())?;
        let (q, _) = self.net.forward_seq(&b.windows, &b.vectors, BATCH, SEQ, &state)?;
        let chosen = q.gather(&b.actions.unsqueeze(2)?, 2)?.squeeze(2)?;
        (chosen - &b.targets)?.sqr()?.mean_all()
    }

    fn train_step(&mut self, b: &Batch) -> candle_core::Result<()> {
        let mut grads = self.loss(b)?.backward()?;
        clip_grad_norm(&mut grads, &self.adam.vars(), 10.0)?;
        self.adam.step(&grads)
    }
}

/// GFLOP/s of a 1024³ candle matmul: the machine's speed at the time, since
/// a shared machine's other load moves every row.
fn calibrate(dev: &Device) -> candle_core::Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (1024, 1024), dev)?;
    let mut times = Vec::new();
    for _ in 0..7 {
        let start = Instant::now();
        a.matmul(&a)?;
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(2.0 * 1024f64.powi(3) / times[3] / 1e9)
}

fn main() -> candle_core::Result<()> {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: no other thread exists yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    let dev = Device::Cpu;
    let layout = ObsLayout::default();
    let threads = rayon::current_num_threads();
    eprintln!(
        "rayon threads: {threads}, CANDLE_NUM_THREADS={}",
        std::env::var("CANDLE_NUM_THREADS").unwrap_or_default()
    );
    let before = calibrate(&dev)?;
    let b = batch(BATCH * SEQ, layout, &dev)?;
    let cpu = AgentNetConfig::cpu();
    let mut rows = Vec::new();

    let mut fast = Learner::new(&cpu, layout, &dev)?;
    // The baseline first: glibc's allocator as it comes, then as the
    // binaries set it (nets::keep_freed_memory cannot be undone).
    rows.push(time("(a0) train step, glibc malloc defaults", ROUNDS, || fast.train_step(&b))?);
    cpl_common::nets::keep_freed_memory();
    rows.push(time("(a) train step, cpu preset, im2col", ROUNDS, || fast.train_step(&b))?);
    // The same step with the heuristic channels (conv1 reads 8, not 4).
    let guided = ObsLayout { heuristic_channels: true, ..layout };
    let guided_batch = batch(BATCH * SEQ, guided, &dev)?;
    let mut wide = Learner::new(&cpu, guided, &dev)?;
    rows.push(time("(a1) train step, heuristic channels", ROUNDS, || wide.train_step(&guided_batch))?);
    // The same step with the LSTM as candle ops, a step at a time, in
    // alternating rounds with the fused one (back-to-back rows of the two
    // disagreed by 30 % between runs on this shared machine).
    let mut stepwise = Learner::new(&AgentNetConfig { recurrence: Recurrence::Candle, ..cpu.clone() }, layout, &dev)?;
    let names = ["(a3) candle-op LSTM, alternating with (a4)", "(a4) fused LSTM, alternating with (a3)"];
    rows.extend(time_pair(names, 3 * ROUNDS, || stepwise.train_step(&b), || fast.train_step(&b))?);
    rows.push(time("    forward_seq + loss only", ROUNDS, || fast.loss(&b).map(|_| ()))?);
    rows.push(time("    forward + backward", ROUNDS, || fast.loss(&b)?.backward().map(|_| ()))?);

    let flat_state = fast.net.initial_state(BATCH * SEQ, &dev)?;
    rows.push(time("    forward + backward, 512 sequences x 1 step", ROUNDS, || {
        let (q, _) = fast.net.forward_seq(&b.windows, &b.vectors, BATCH * SEQ, 1, &flat_state)?;
        q.sqr()?.mean_all()?.backward().map(|_| ())
    })?);

    let agents = batch(AGENTS, layout, &dev)?;
    let state = fast.net.initial_state(AGENTS, &dev)?;
    rows.push(time("(b) inference step, 64 agents, cpu preset", 51, || {
        fast.net.step(&agents.windows, &agents.vectors, &state).map(|_| ())
    })?);
    let paper = Learner::new(&AgentNetConfig::paper(), layout, &dev)?;
    let paper_state = paper.net.initial_state(AGENTS, &dev)?;
    rows.push(time("    inference step, 64 agents, paper preset", ROUNDS, || {
        paper.net.step(&agents.windows, &agents.vectors, &paper_state).map(|_| ())
    })?);

    // The convolutions of the cpu preset alone, at the training batch. The
    // backward rows use loss = sum(y), whose broadcast gradient candle
    // materialises with a strided pass, so they overstate the backward.
    let rows_n = BATCH * SEQ;
    for (i, (c, o, side)) in [(OBS_CHANNELS, 32, 11), (32, 32, 11), (32, 64, 5)].into_iter().enumerate() {
        let x = Tensor::randn(0f32, 1.0, (rows_n, side, side, c), &dev)?;
        let w = candle_core::Var::randn(0f32, 0.1, (o, c, 3, 3), &dev)?;
        let bias = candle_core::Var::zeros(o, DType::F32, &dev)?;
        let conv = Conv2d::from_tensors(w.as_tensor().clone(), bias.as_tensor().clone(), 1, ConvImpl::Im2col)?;
        let flops = 2.0 * (rows_n * side * side * c * 9 * o) as f64;
        let row = time(&format!("    conv{} {c}->{o} on {side}x{side}: forward", i + 1), ROUNDS, || {
            conv.forward_nhwc(&x, true).map(|_| ())
        })?;
        if let Some(r) = &row {
            eprintln!("    {:.1} GFLOP/s", flops / r.times_ms[r.times_ms.len() / 2] / 1e6);
        }
        rows.push(row);
        // As in the network, the first layer's input needs no gradient.
        let x = if i == 0 { x } else { candle_core::Var::from_tensor(&x)?.as_tensor().clone() };
        let name = format!("    conv{} {c}->{o} on {side}x{side}: forward + backward", i + 1);
        rows.push(time(&name, ROUNDS, || conv.forward_nhwc(&x, true)?.sum_all()?.backward().map(|_| ()))?);
    }

    let mut slow = Learner::new(&AgentNetConfig { conv: ConvImpl::Candle, ..cpu }, layout, &dev)?;
    rows.push(time("(c) train step, cpu preset, candle conv2d", ROUNDS, || slow.train_step(&b))?);

    let after = calibrate(&dev)?;
    println!();
    println!("machine: 1024^3 matmul at {before:.0} GFLOP/s before, {after:.0} after (about 85 when idle)");
    println!("threads: {threads}; train batch: {BATCH} sequences x {SEQ} steps = {} windows of 4x11x11", BATCH * SEQ);
    println!("| {:<45} | {:>10} | {:>8} | {:>8} | {:>6} |", "benchmark", "median ms", "min", "max", "rounds");
    println!("|{:-<47}|{:->12}|{:->10}|{:->10}|{:->8}|", "", "", "", "", "");
    let rows: Vec<Row> = rows.into_iter().flatten().collect();
    for row in &rows {
        let t = &row.times_ms;
        println!(
            "| {:<45} | {:>10.2} | {:>8.2} | {:>8.2} | {:>6} |",
            row.name,
            t[t.len() / 2],
            t[0],
            t[t.len() - 1],
            t.len()
        );
    }
    let median =
        |prefix: &str| rows.iter().find(|r| r.name.starts_with(prefix)).map(|r| r.times_ms[r.times_ms.len() / 2]);
    if let (Some(a0), Some(a)) = (median("(a0)"), median("(a)")) {
        println!("keep_freed_memory on the train step: {a0:.1} -> {a:.1} ms ({:.2}x)", a0 / a);
    }
    if let (Some(a3), Some(a4)) = (median("(a3)"), median("(a4)")) {
        println!("fused LSTM, alternating rounds: {a3:.1} -> {a4:.1} ms ({:.2}x)", a3 / a4);
    }
    if let (Some(a), Some(a1)) = (median("(a)"), median("(a1)")) {
        println!("heuristic channels on the train step: {a:.1} -> {a1:.1} ms ({:.2}x)", a1 / a);
    }
    if let (Some(a), Some(c)) = (median("(a)"), median("(c)")) {
        println!("speedup of im2col over candle conv2d on the train step: {:.1}x", c / a);
    }
    Ok(())
}
