//! Instance folders read in process: what a name promises about its files
//! (agents, density), the density tolerance against the shared PICO set and
//! `cpl-actor generate` output, and how every bad file is reported.

#[path = "../../common/tests/support/benchmarks.rs"]
mod benchmarks;
mod support;

use std::path::Path;

use cpl_actor::generate::generate;
use cpl_actor::instances::{Filter, InstanceError, density_tolerance, discover, discover_all, load_all, select};
use cpl_common::movingai::{map_text, scen_text};
use cpl_common::{Instance, Rng, WorldSpec};
use support::tmp;


/// Writes `world` as the pair `{name}.map` / `{name}.scen` in `dir`.
fn write_pair(dir: &Path, name: &str, world: &Instance) {
    std::fs::write(dir.join(format!("{name}.map")), map_text(&world.grid)).unwrap();
    std::fs::write(dir.join(format!("{name}.scen")), scen_text(world, &format!("{name}.map"))).unwrap();
}

fn world(size: u32, density: f64, agents: usize, seed: u64) -> Instance {
    WorldSpec { width: size, height: size, density, agents }.generate(&mut Rng::new(seed)).unwrap()
}

/// The load errors of the instances in `dir`, displayed.
fn load_errors(dir: &Path) -> Vec<String> {
    let files = discover(dir, &Filter::default()).unwrap();
    load_all(&files).1.iter().map(|e| e.to_string()).collect()
}

#[test]
fn the_scenario_must_have_as_many_rows_as_the_name_has_agents() {
    let dir = tmp("rows");
    write_pair(&dir, "8_0.0_0", &world(20, 0.0, 9, 1));
    write_pair(&dir, "8_0.0_1", &world(20, 0.0, 7, 2));
    write_pair(&dir, "8_0.0_2", &world(20, 0.0, 8, 3));
    let errors = load_errors(&dir);
    assert_eq!(errors.len(), 2, "{errors:?}");
    assert!(errors[0].ends_with("8_0.0_0.scen: the name says 8 agents, the scenario has 9 rows"), "{errors:?}");
    assert!(errors[1].ends_with("8_0.0_1.scen: the name says 8 agents, the scenario has 7 rows"), "{errors:?}");
}

#[test]
fn the_map_must_have_about_the_density_of_its_name() {
    let dir = tmp("density");
    let ten = world(20, 0.1, 8, 4);
    let thirty = world(20, 0.3, 8, 4);
    let (o10, o30) = (ten.grid.obstacle_count(), thirty.grid.obstacle_count());
    assert!((30..=50).contains(&o10) && (100..=140).contains(&o30), "{o10} and {o30} obstacles");
    write_pair(&dir, "8_0.3_0", &ten);
    write_pair(&dir, "8_0.1_0", &ten);
    write_pair(&dir, "8_0.1_1", &thirty);
    write_pair(&dir, "8_0.3_1", &thirty);
    let errors = load_errors(&dir);
    assert_eq!(errors.len(), 2, "only the names that fit pass: {errors:?}");
    let want = format!("8_0.1_1.map: the name says obstacle density 0.1, the map has {o30} obstacles in 400 cells");
    assert!(errors[0].contains(&want) && errors[0].ends_with("more than 0.100 away"), "{errors:?}");
    let want = format!("8_0.3_0.map: the name says obstacle density 0.3, the map has {o10} obstacles in 400 cells");
    assert!(errors[1].contains(&want) && errors[1].ends_with("more than 0.115 away"), "{errors:?}");
}

#[test]
fn every_pico_world_fits_its_name() {
    let pico = benchmarks::shared_benchmarks().join("pico-20x20");
    let files = discover(&pico, &Filter::default()).unwrap();
    assert_eq!(files.len(), 1600);
    let (loaded, invalid) = load_all(&files);
    assert!(invalid.is_empty(), "{:?}", invalid.iter().map(|e| e.to_string()).collect::<Vec<_>>());
    // The margin the tolerance leaves on the worst PICO map (0.095 at 0.2).
    let worst = loaded
        .iter()
        .map(|l| (l.instance.grid.density() - l.file.density).abs() / density_tolerance(l.file.density, 400))
        .fold(0.0, f64::max);
    assert!((0.9..=1.0).contains(&worst), "worst gap / tolerance {worst}");
}

#[test]
fn generated_worlds_fit_their_names() {
    // What `cpl-actor generate` writes, over sizes and densities beyond the
    // benchmark's, 200 worlds each; and a few of each through the files.
    let mut worst: f64 = 0.0;
    for size in [5, 8, 12, 20, 32] {
        for density in [0.0, 0.1, 0.2, 0.3, 0.4] {
            let spec = WorldSpec { width: size, height: size, density, agents: 2 };
            for id in 0..200 {
                let w = spec.generate(&mut Rng::derive(size as u64, id)).unwrap();
                let gap = (w.grid.density() - density).abs() / density_tolerance(density, w.grid.num_cells());
                worst = worst.max(gap);
            }
            let dir = tmp(&format!("gen-{size}-{density}"));
            generate(&spec, 5, 7, &dir).unwrap();
            assert_eq!(load_errors(&dir), Vec::<String>::new());
        }
    }
    assert!(worst <= 1.0 && worst > 0.5, "worst gap / tolerance {worst}");
}

#[test]
fn every_bad_file_in_a_folder_is_reported() {
    let dir = tmp("bad");
    let w = world(10, 0.0, 2, 5);
    for name in ["2_0.0_0", "2_0.0_1", "2_0.0_2", "2_0.0_3", "room"] {
        write_pair(&dir, name, &w);
    }
    std::fs::remove_file(dir.join("2_0.0_1.map")).unwrap();
    std::fs::remove_file(dir.join("2_0.0_2.scen")).unwrap();
    std::fs::write(dir.join("2_0.0_3.scen"), "version 7\n").unwrap();
    std::fs::write(dir.join("README.md"), "not an instance").unwrap();
    let found = discover_all(&dir, &Filter::default()).unwrap();
    assert_eq!(found.files.iter().map(|f| f.name.as_str()).collect::<Vec<_>>(), ["2_0.0_0", "2_0.0_3"]);
    let problems: Vec<String> = found.invalid.iter().map(|e| e.to_string()).collect();
    assert_eq!(problems.len(), 3, "{problems:?}");
    assert!(problems[0].contains("2_0.0_1.scen has no map beside it"), "{problems:?}");
    assert!(problems[1].contains("2_0.0_2.map has no scenario beside it"), "{problems:?}");
    assert!(problems[2].contains("room.map: instance names must look like"), "{problems:?}");
    // Strict selection names all four, the unreadable scenario included.
    let e = select(&dir, &Filter::default(), false).unwrap_err();
    let InstanceError::Invalid(all) = &e else { panic!("{e}") };
    assert_eq!(all.len(), 4, "{e}");
    assert!(e.to_string().contains("2_0.0_3.scen:1: expected 'version 1', got 'version 7'"), "{e}");
    assert!(e.to_string().starts_with("4 invalid instance file(s)"), "{e}");
    let files: Vec<&Path> = all.iter().map(|e| e.file().unwrap()).collect();
    let want = ["2_0.0_1.scen", "2_0.0_2.map", "room.map", "2_0.0_3.scen"].map(|f| dir.join(f));
    assert_eq!(files, want);
    // Skipping keeps the one good instance and the four problems.
    let chosen = select(&dir, &Filter::default(), true).unwrap();
    assert_eq!(chosen.instances.len(), 1);
    assert_eq!(chosen.instances[0].file.name, "2_0.0_0");
    assert_eq!(chosen.invalid.len(), 4);
    // The filter leaves out what it does not select, bad or not; a bad name
    // cannot be filtered, so it stays.
    let other = Filter { agents: vec![8], densities: vec![] };
    let e = select(&dir, &other, false).unwrap_err().to_string();
    assert!(e.starts_with("1 invalid instance file(s)") && e.contains("room.map"), "{e}");
}

#[test]
fn empty_and_unmatched_folders_say_so() {
    let dir = tmp("empty");
    std::fs::write(dir.join("notes.txt"), "").unwrap();
    let e = discover(&dir, &Filter::default()).unwrap_err().to_string();
    let pairs = "(instances are {agents}_{density}_{id}.map/.scen pairs)";
    assert_eq!(e, format!("folder {} holds no .scen files {pairs}", dir.display()));
    write_pair(&dir, "2_0.0_0", &world(10, 0.0, 2, 6));
    let e = discover(&dir, &Filter { agents: vec![4], densities: vec![0.1] }).unwrap_err().to_string();
    assert_eq!(e, format!("no instances in {} match agents 4 and density 0.1", dir.display()));
}
