//! The step loop allocates nothing once warmed up: `Env::step`, the legal
//! masks and `Observer::encode` / `encode_state` reuse their buffers.
//! Counted with a global allocator, so this file is its own test binary;
//! only this test's own thread is counted (the harness may allocate on its
//! threads meanwhile: a CI run once saw 4 allocations while this thread
//! made none in the same code, run in place).

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use cpl_common::obs::STATE_CHANNELS;
use cpl_common::{Action, AgentIndex, Env, ObsLayout, Observer, Rng, WorldSpec};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Set on the thread whose allocations count.
    static COUNTED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

fn count() {
    if COUNTED.with(|c| c.get()) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn step_and_encode_do_not_allocate() {
    COUNTED.with(|c| c.set(true));
    // The counter counts: one allocation on this thread shows.
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    drop(std::hint::black_box(vec![1u8; 16]));
    assert_eq!(ALLOCATIONS.load(Ordering::Relaxed) - before, 1);
    for (agents, density) in [(8, 0.1), (64, 0.3), (200, 0.1)] {
        let spec = WorldSpec { width: 20, height: 20, density, agents };
        let worlds: Vec<_> = (0..4).map(|i| spec.generate(&mut Rng::derive(5, i)).unwrap()).collect();
        let layout = ObsLayout::new(11, agents);
        let mut env = Env::new(&worlds[0], 64);
        let mut obs = Observer::new(env.grid(), layout).unwrap();
        let mut windows = vec![0.0; agents * layout.window_len()];
        let mut vectors = vec![0.0; agents * layout.vector_len()];
        let mut state = vec![0.0; STATE_CHANNELS * 400];
        let mut masks = vec![false; agents * Action::COUNT];
        let mut actions = vec![Action::Stay; agents];
        let mut rng = Rng::new(1);
        let mut run = |env: &mut Env, obs: &mut Observer, steps: usize| {
            for _ in 0..steps {
                env.legal_actions_into(&mut masks);
                for (a, m) in actions.iter_mut().zip(masks.chunks_exact(Action::COUNT)) {
                    let pick = rng.below(5) as usize;
                    *a = if m[pick] { Action::ALL[pick] } else { Action::Stay };
                }
                env.step(&actions);
                obs.encode(env.positions(), env.goals(), env.arrived(), AgentIndex::OneHot, &mut windows, &mut vectors).unwrap();
                obs.encode_state(env.positions(), env.goals(), &mut state).unwrap();
                if env.is_done() {
                    break;
                }
            }
        };
        run(&mut env, &mut obs, 5); // warm-up: scratch buffers reach their size
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        run(&mut env, &mut obs, 50);
        // A new episode on a world of the same size reuses the buffers too.
        for w in &worlds[1..] {
            env.reset(w);
            obs.reset(env.grid());
            run(&mut env, &mut obs, 50);
        }
        let after = ALLOCATIONS.load(Ordering::Relaxed);
        assert_eq!(after - before, 0, "{agents} agents: the step loop allocated {} times", after - before);
    }
}
