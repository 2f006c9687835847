//! Seeded worlds: determinism, placement rules, refusals, and pins.

use cpl_common::rng::splitmix64;
use cpl_common::world::{MAX_SIDE, WorldError};
use cpl_common::{Instance, Rng, WorldSpec};

fn spec(width: u32, height: u32, density: f64, agents: usize) -> WorldSpec {
    WorldSpec { width, height, density, agents }
}

/// The map with agent `i`'s start as `a + i`, its goal as `A + i`.
fn draw(w: &Instance) -> Vec<String> {
    let g = &w.grid;
    (0..g.height())
        .map(|y| {
            (0..g.width())
                .map(|x| {
                    let c = g.cell(x, y);
                    if let Some(i) = w.starts.iter().position(|&s| s == c) {
                        (b'a' + i as u8) as char
                    } else if let Some(i) = w.goals.iter().position(|&s| s == c) {
                        (b'A' + i as u8) as char
                    } else if g.is_blocked(c) {
                        '@'
                    } else {
                        '.'
                    }
                })
                .collect()
        })
        .collect()
}

#[test]
fn rng_stream_is_pinned() {
    // xoshiro256++ seeded by SplitMix64; values checked against an
    // independent implementation of the published algorithms.
    let mut r = Rng::new(42);
    assert_eq!(
        [r.next_u64(), r.next_u64(), r.next_u64()],
        [0xd076_4d4f_4476_689f, 0x519e_4174_576f_3791, 0xfbe0_7cfb_0c24_ed8c]
    );
    assert_eq!(Rng::new(0).next_u64(), 0x5317_5d61_490b_23df);
    let mut s = 0u64;
    assert_eq!(splitmix64(&mut s), 0xe220_a839_7b1d_cdaf);
    let mut d = Rng::derive(3, 5);
    assert_eq!(d.next_u64(), 0x9020_e24b_fcb3_7252);
    assert_eq!(d.below(1000), 857);
}

#[test]
fn rng_helpers() {
    let mut r = Rng::new(1);
    for n in [1u32, 2, 3, 7, 1000, u32::MAX] {
        for _ in 0..200 {
            assert!(r.below(n) < n);
        }
    }
    for _ in 0..1000 {
        let u = r.unit_f64();
        assert!((0.0..1.0).contains(&u));
    }
    let mut v: Vec<u32> = (0..50).collect();
    r.shuffle(&mut v);
    assert_ne!(v, (0..50).collect::<Vec<_>>());
    v.sort();
    assert_eq!(v, (0..50).collect::<Vec<_>>());
}

#[test]
fn small_world_is_pinned_exactly() {
    // Observed once and pinned: any change to the generator fails here.
    let w = spec(10, 6, 0.25, 3).generate(&mut Rng::new(7)).unwrap();
    assert_eq!(draw(&w), vec!["@@....c.a@", "@@.@.@@@@.", ".C...@@@..", ".@........", "B.@.@b.@..", "@.@.A.@...",]);
    let xy = |cs: &[u32]| cs.iter().map(|&c| w.grid.xy(c)).collect::<Vec<_>>();
    assert_eq!(xy(&w.starts), vec![(8, 0), (5, 4), (6, 0)]);
    assert_eq!(xy(&w.goals), vec![(4, 5), (0, 4), (1, 2)]);
    assert_eq!(w.grid.obstacle_count(), 20);
}

#[test]
fn twenty_by_twenty_world_is_pinned() {
    let w = spec(20, 20, 0.3, 4).generate(&mut Rng::new(2024)).unwrap();
    assert_eq!(w.grid.obstacle_count(), 123);
    assert_eq!(w.starts, vec![384, 265, 31, 182]);
    assert_eq!(w.goals, vec![193, 14, 253, 266]);
}

#[test]
fn generation_is_deterministic() {
    for seed in 0..20 {
        for &(wd, ht, d, k) in &[(20, 20, 0.2, 16), (7, 13, 0.35, 5), (32, 8, 0.0, 30)] {
            let s = spec(wd, ht, d, k);
            let mut r1 = Rng::new(seed);
            let mut r2 = Rng::new(seed);
            let a = s.generate(&mut r1).unwrap();
            let b = s.generate(&mut r2).unwrap();
            assert_eq!(a, b);
            // Both consumed the same draws.
            assert_eq!(r1.next_u64(), r2.next_u64());
            assert_eq!((a.grid.width(), a.grid.height(), a.num_agents()), (wd, ht, k));
            assert_eq!(a.goals.len(), k);
        }
    }
    // Different seeds, and successive draws from one generator, differ.
    let s = spec(20, 20, 0.2, 16);
    let a = s.generate(&mut Rng::new(5)).unwrap();
    assert_ne!(a, s.generate(&mut Rng::new(6)).unwrap());
    let mut r = Rng::new(5);
    let first = s.generate(&mut r).unwrap();
    let second = s.generate(&mut r).unwrap();
    assert_eq!(first, a);
    assert_ne!(first, second);
}

#[test]
fn derived_streams_give_order_independent_world_sets() {
    let s = spec(16, 16, 0.2, 8);
    let forward: Vec<Instance> = (0..10).map(|i| s.generate(&mut Rng::derive(99, i)).unwrap()).collect();
    let backward: Vec<Instance> = (0..10).rev().map(|i| s.generate(&mut Rng::derive(99, i)).unwrap()).collect();
    for i in 0..10 {
        assert_eq!(forward[i], backward[9 - i]);
    }
    for i in 1..10 {
        assert_ne!(forward[0], forward[i]);
    }
}

#[test]
fn placement_rules_hold_on_many_worlds() {
    let cases = [
        (20, 20, 0.0, 64),
        (20, 20, 0.3, 32),
        (8, 8, 0.45, 4),
        (5, 5, 0.0, 24), // as crowded as allowed: 25 cells, 24 agents
        (1, 9, 0.0, 3),
        (30, 3, 0.25, 10),
    ];
    for seed in 0..40 {
        for &(wd, ht, d, k) in &cases {
            let w = match spec(wd, ht, d, k).generate(&mut Rng::new(seed)) {
                Ok(w) => w,
                Err(WorldError::Crowded { .. }) if d > 0.4 => continue,
                Err(e) => panic!("{e}"),
            };
            let (labels, sizes) = w.grid.regions();
            let region = labels[w.starts[0] as usize];
            let largest = *sizes.iter().max().unwrap();
            assert_eq!(sizes[region as usize], largest, "agents live in the largest region");
            let first_largest = sizes.iter().position(|&s| s == largest).unwrap();
            assert_eq!(region as usize, first_largest, "the first of equally large regions");
            for i in 0..k {
                assert!(w.grid.is_free(w.starts[i]) && w.grid.is_free(w.goals[i]));
                assert_ne!(w.starts[i], w.goals[i], "no agent starts on its goal");
                assert_eq!(labels[w.starts[i] as usize], region);
                assert_eq!(labels[w.goals[i] as usize], region);
                assert!((w.starts[i] as usize) < w.grid.num_cells());
            }
            let mut s = w.starts.clone();
            s.sort();
            s.dedup();
            let mut g = w.goals.clone();
            g.sort();
            g.dedup();
            assert_eq!((s.len(), g.len()), (k, k), "distinct starts and goals");
            if d == 0.0 {
                assert_eq!(w.grid.obstacle_count(), 0);
            }
        }
    }
}

#[test]
fn the_smallest_worlds() {
    // Two cells, one agent: it starts on one and heads for the other.
    for seed in 0..10 {
        let w = spec(2, 1, 0.0, 1).generate(&mut Rng::new(seed)).unwrap();
        let mut both = vec![w.starts[0], w.goals[0]];
        both.sort();
        assert_eq!(both, vec![0, 1]);
    }
    // One cell has no room for a start and a different goal.
    let err = spec(1, 1, 0.0, 1).generate(&mut Rng::new(0)).unwrap_err();
    assert!(matches!(err, WorldError::Crowded { width: 1, height: 1, agents: 1, .. }));
}

#[test]
fn bad_specs_are_refused_with_clear_messages() {
    let mut r = Rng::new(0);
    let e = spec(0, 5, 0.1, 1).generate(&mut r).unwrap_err();
    assert_eq!(e, WorldError::Size { width: 0, height: 5 });
    assert_eq!(e.to_string(), format!("grid size 0x5 is out of range: each side must be 1..={MAX_SIDE}"));
    assert_eq!(spec(5, MAX_SIDE + 1, 0.1, 1).validate(), Err(WorldError::Size { width: 5, height: MAX_SIDE + 1 }));
    assert_eq!(spec(MAX_SIDE, MAX_SIDE, 0.1, 1).validate(), Ok(()));
    for d in [1.0, 1.5, -0.1, f64::NAN] {
        let e = spec(5, 5, d, 1).validate().unwrap_err();
        assert!(matches!(e, WorldError::Density(_)), "{d}");
        assert!(e.to_string().contains("expected a number in [0, 1)"));
    }
    let e = spec(5, 5, 0.1, 0).generate(&mut r).unwrap_err();
    assert_eq!(e, WorldError::NoAgents(0));
    assert!(e.to_string().contains("at least 1"));
    let e = spec(2, 2, 0.0, 4).generate(&mut r).unwrap_err();
    assert_eq!(e, WorldError::Crowded { width: 2, height: 2, density: 0.0, agents: 4 });
    let msg = e.to_string();
    assert!(msg.contains("2x2") && msg.contains("4 agents") && msg.contains("1000 attempts"), "{msg}");
}
