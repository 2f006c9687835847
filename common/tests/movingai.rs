//! The MovingAI `.map` / `.scen` formats: round trips, a real benchmark file
//! from the shared set, and every refusal with its file, line and problem.

#[path = "support/benchmarks.rs"]
mod benchmarks;

use std::path::{Path, PathBuf};

use cpl_common::grid::Grid;
use cpl_common::movingai::{
    FormatError, ScenEntry, instance_from_scen, map_text, parse_map, parse_scen, read_instance, read_map, read_scen,
    scen_text,
};
use cpl_common::{Instance, Rng, WorldSpec};

const MAP: &str = "maps/room.map";
const SCEN: &str = "scens/room-1.scen";

/// 4x3, blocked (1,0) and (2,1).
const ROOM: &str = "type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n";

fn room() -> Grid {
    parse_map(ROOM, Path::new(MAP)).unwrap()
}

fn row(sx: u32, sy: u32, gx: u32, gy: u32) -> String {
    format!("0\troom.map\t4\t3\t{sx}\t{sy}\t{gx}\t{gy}\t1")
}

fn scen(rows: &[String]) -> String {
    let mut s = String::from("version 1\n");
    for r in rows {
        s.push_str(r);
        s.push('\n');
    }
    s
}

/// The error of parsing `text` as a map, displayed.
fn map_err(text: &str) -> String {
    let e = parse_map(text, Path::new(MAP)).unwrap_err();
    e.to_string()
}

fn scen_err(text: &str) -> String {
    parse_scen(text, Path::new(SCEN)).unwrap_err().to_string()
}

/// The error of building an instance of the room from scenario text.
fn instance_err(text: &str, agents: Option<usize>) -> String {
    let entries = parse_scen(text, Path::new(SCEN)).unwrap();
    instance_from_scen(&room(), &entries, agents, Path::new(SCEN)).unwrap_err().to_string()
}

#[track_caller]
fn assert_msg(msg: &str, prefix: &str, words: &[&str]) {
    assert!(msg.starts_with(prefix), "{msg:?} does not start with {prefix:?}");
    for w in words {
        assert!(msg.contains(w), "{msg:?} does not mention {w:?}");
    }
}

// ---------------------------------------------------------------- reading

#[test]
fn parses_every_cell_kind() {
    let g = parse_map("type octile\nheight 2\nwidth 7\nmap\n.GS@OTW\n@.....W\n", Path::new(MAP)).unwrap();
    assert_eq!((g.width(), g.height()), (7, 2));
    let blocked: Vec<bool> = "...@@@@@.....@".bytes().map(|b| b == b'@').collect();
    assert_eq!(g.blocked_mask(), &blocked[..]);
}

#[test]
fn parses_header_in_any_order_and_crlf() {
    let a = room();
    assert_eq!((a.width(), a.height()), (4, 3));
    assert_eq!(a, Grid::from_ascii(&[".@..", "..@.", "...."]));
    let b = parse_map("width 4\r\n\r\ntype octile\r\nheight 3\r\nmap\r\n.@..\r\n..@.\r\n....\r\n\r\n", Path::new(MAP))
        .unwrap();
    assert_eq!(a, b);
}

#[test]
fn parses_a_scenario() {
    let text = "\nversion 1\n0\troom.map\t4\t3\t0\t0\t3\t2\t5\n\n3\troom.map\t4\t3\t2\t0\t0\t2\t4.5\r\n";
    let e = parse_scen(text, Path::new(SCEN)).unwrap();
    assert_eq!(
        e,
        vec![
            ScenEntry {
                bucket: 0,
                map: "room.map".into(),
                width: 4,
                height: 3,
                start: (0, 0),
                goal: (3, 2),
                optimal_length: 5.0,
                line: 3
            },
            ScenEntry {
                bucket: 3,
                map: "room.map".into(),
                width: 4,
                height: 3,
                start: (2, 0),
                goal: (0, 2),
                optimal_length: 4.5,
                line: 5
            },
        ]
    );
    // Space-separated rows are read too.
    let e2 = parse_scen("version 1\n0 room.map 4 3 0 0 3 2 5\n", Path::new(SCEN)).unwrap();
    assert_eq!(e2[0].goal, (3, 2));
    let inst = instance_from_scen(&room(), &e, None, Path::new(SCEN)).unwrap();
    assert_eq!(inst.starts, vec![0, 2]);
    assert_eq!(inst.goals, vec![11, 8]);
    // The first k rows are the k agents.
    let one = instance_from_scen(&room(), &e, Some(1), Path::new(SCEN)).unwrap();
    assert_eq!((one.starts, one.goals), (vec![0], vec![11]));
}

#[test]
fn only_the_first_k_rows_are_checked() {
    // Row 3 is for another map; asking for two agents never looks at it.
    let text = scen(&[row(0, 0, 3, 2), row(2, 0, 0, 2), "0\tbig.map\t9\t9\t8\t8\t1\t1\t9".to_string()]);
    let e = parse_scen(&text, Path::new(SCEN)).unwrap();
    assert!(instance_from_scen(&room(), &e, Some(2), Path::new(SCEN)).is_ok());
    assert!(instance_from_scen(&room(), &e, None, Path::new(SCEN)).is_err());
}

#[test]
fn agents_may_start_on_their_goals_and_on_each_others_goals() {
    let text = scen(&[row(0, 0, 0, 0), row(3, 2, 0, 2), row(0, 2, 3, 2)]);
    let e = parse_scen(&text, Path::new(SCEN)).unwrap();
    let inst = instance_from_scen(&room(), &e, None, Path::new(SCEN)).unwrap();
    assert_eq!(inst.starts, vec![0, 11, 8]);
    assert_eq!(inst.goals, vec![0, 8, 11]);
}

// ---------------------------------------------------------------- writing and round trips

#[test]
fn map_and_scen_text_exact() {
    let g = Grid::from_ascii(&[".@..", "..@.", "...."]);
    assert_eq!(map_text(&g), "type octile\nheight 3\nwidth 4\nmap\n.@..\n..@.\n....\n");
    let inst = Instance { grid: g.clone(), starts: vec![0, 3], goals: vec![11, 8] };
    assert_eq!(
        scen_text(&inst, "room.map"),
        "version 1\n0\troom.map\t4\t3\t0\t0\t3\t2\t5\n0\troom.map\t4\t3\t3\t0\t0\t2\t5\n"
    );
}

/// How many of the 60 drawn specs generate a world: all (observed, then pinned).
const CHECKED: usize = 60;

#[test]
fn random_worlds_round_trip() {
    let mut checked = 0;
    for seed in 0..60u64 {
        let mut rng = Rng::derive(4242, seed);
        let width = 1 + rng.below(40);
        let height = 1 + rng.below(40);
        let density = [0.0, 0.1, 0.3][rng.below(3) as usize];
        let agents = 1 + rng.below(((width * height) / 4).clamp(1, 30)) as usize;
        let Ok(inst) = (WorldSpec { width, height, density, agents }).generate(&mut rng) else {
            continue;
        };
        let grid = parse_map(&map_text(&inst.grid), Path::new(MAP)).unwrap();
        assert_eq!(grid, inst.grid, "seed {seed}");
        let text = scen_text(&inst, "w.map");
        let entries = parse_scen(&text, Path::new(SCEN)).unwrap();
        assert_eq!(entries.len(), agents);
        for (i, e) in entries.iter().enumerate() {
            assert_eq!(e.line, i + 2);
            assert_eq!((e.map.as_str(), e.width, e.height, e.bucket), ("w.map", width, height, 0));
            assert_eq!(e.start, inst.grid.xy(inst.starts[i]));
            assert_eq!(e.goal, inst.grid.xy(inst.goals[i]));
            let d = inst.grid.distances(inst.goals[i])[inst.starts[i] as usize];
            assert_eq!(e.optimal_length, d as f64, "shortest path length");
        }
        assert_eq!(instance_from_scen(&grid, &entries, None, Path::new(SCEN)).unwrap(), inst);
        // Writing what was read gives the same text.
        assert_eq!(map_text(&grid), map_text(&inst.grid));
        checked += 1;
    }
    // Specs too crowded to generate are skipped; pinned so that a generator
    // change that skips them all cannot pass unnoticed.
    assert_eq!(checked, CHECKED, "worlds round-tripped of 60 drawn");
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cpl-common-movingai-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn files_round_trip() {
    let dir = temp_dir("files");
    let inst = WorldSpec { width: 12, height: 9, density: 0.2, agents: 6 }.generate(&mut Rng::new(3)).unwrap();
    let map = dir.join("w.map");
    let sc = dir.join("w.scen");
    std::fs::write(&map, map_text(&inst.grid)).unwrap();
    std::fs::write(&sc, scen_text(&inst, "w.map")).unwrap();
    assert_eq!(read_map(&map).unwrap(), inst.grid);
    assert_eq!(read_scen(&sc).unwrap().len(), 6);
    assert_eq!(read_instance(&map, &sc, None).unwrap(), inst);
    let four = read_instance(&map, &sc, Some(4)).unwrap();
    assert_eq!(four.starts, inst.starts[..4]);
    assert_eq!(four.goals, inst.goals[..4]);
    // Errors from files name the file.
    let e = read_instance(&map, &sc, Some(7)).unwrap_err().to_string();
    assert_msg(&e, &sc.display().to_string(), &["asked for 7 agents", "6 rows"]);
    let missing = dir.join("missing.map");
    let e = read_map(&missing).unwrap_err();
    assert!(matches!(e, FormatError::Io { .. }));
    assert_msg(&e.to_string(), &format!("cannot read {}", missing.display()), &[]);
    assert!(read_instance(&missing, &sc, None).unwrap_err().to_string().contains("missing.map"));
    let e = read_scen(&dir.join("missing.scen")).unwrap_err().to_string();
    assert_msg(&e, "cannot read", &["missing.scen"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn real_benchmark_file() {
    let dir = benchmarks::shared_benchmarks().join("pico-20x20");
    let (map, sc) = (dir.join("16_0.1_0.map"), dir.join("16_0.1_0.scen"));
    let inst = read_instance(&map, &sc, None).unwrap();
    assert_eq!((inst.grid.width(), inst.grid.height(), inst.num_agents()), (20, 20, 16));
    let text = std::fs::read_to_string(&map).unwrap();
    assert_eq!(map_text(&inst.grid), text.replace("\r\n", "\n"), "our writer reproduces the file");
    let entries = read_scen(&sc).unwrap();
    assert_eq!(entries.len(), 16);
    for e in entries {
        assert_eq!(e.map, "16_0.1_0.map");
        let g = &inst.grid;
        let d = g.distances(g.cell(e.goal.0, e.goal.1))[g.cell(e.start.0, e.start.1) as usize];
        assert_eq!(e.optimal_length, d as f64, "line {}", e.line);
    }
}

// ---------------------------------------------------------------- map refusals

#[test]
fn malformed_header_lines() {
    let m = map_err("type octile\nhieght 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n");
    assert_msg(&m, "maps/room.map:2: ", &["expected a header line", "'hieght 3'"]);
    let m = map_err("type\nheight 3\nwidth 4\nmap\n");
    assert_msg(&m, "maps/room.map:1: ", &["expected a header line", "got 'type'"]);
    let m = map_err("type octile\nheight 3 4\nwidth 4\nmap\n");
    assert_msg(&m, "maps/room.map:2: ", &["expected a header line", "'height 3 4'"]);
    let m = map_err("\n\ntype octile\nmap extra\n");
    assert_msg(&m, "maps/room.map:4: ", &["expected a header line", "'map extra'"]);
}

#[test]
fn map_types_other_than_octile() {
    let m = map_err("type foo\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n");
    assert_msg(&m, "maps/room.map:1: ", &["map type must be 'octile'", "got 'foo'"]);
    let m = map_err("height 3\nwidth 4\ntype Octile\nmap\n.@..\n..T.\nG..S\n");
    assert_msg(&m, "maps/room.map:3: ", &["got 'Octile'"]);
}

#[test]
fn missing_header_lines() {
    let m = map_err("type octile\nheight 3\nwidth 4\n.@..\n");
    assert_msg(&m, "maps/room.map:4: ", &["expected a header line", "'.@..'"]);
    let m = map_err("type octile\nheight 3\nwidth 4\n");
    assert_msg(&m, "maps/room.map: ", &["no 'map' line"]);
    let m = map_err("");
    assert_msg(&m, "maps/room.map: ", &["no 'map' line"]);
    let m = map_err("type octile\nheight 3\nmap\n.@..\n");
    assert_msg(&m, "maps/room.map:3: ", &["no 'width' line"]);
    let m = map_err("type octile\nwidth 4\n\nmap\n.@..\n");
    assert_msg(&m, "maps/room.map:4: ", &["no 'height' line"]);
    let m = map_err("height 3\nwidth 4\nmap\n.@..\n");
    assert_msg(&m, "maps/room.map:3: ", &["no 'type' line"]);
}

#[test]
fn bad_width_and_height() {
    for (text, line, words) in [
        ("type octile\nheight 3\nwidth 0\nmap\n", 3, &["width must be a whole number from 1 to 1024", "'0'"][..]),
        ("type octile\nheight 3\nwidth 1025\nmap\n", 3, &["width must be", "'1025'"][..]),
        ("type octile\nheight -3\nwidth 4\nmap\n", 2, &["height must be a whole number", "'-3'"][..]),
        ("type octile\nheight three\nwidth 4\nmap\n", 2, &["height must be", "'three'"][..]),
        ("type octile\nheight 2.5\nwidth 4\nmap\n", 2, &["height must be", "'2.5'"][..]),
    ] {
        assert_msg(&map_err(text), &format!("maps/room.map:{line}: "), words);
    }
}

#[test]
fn wrong_row_length() {
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T\nG..S\n");
    assert_msg(&m, "maps/room.map:6: ", &["map row has 3 cells", "width 4"]);
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S.\n");
    assert_msg(&m, "maps/room.map:7: ", &["map row has 5 cells", "width 4"]);
    // A blank line among the rows is a row of no cells.
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n\n..T.\nG..S\n");
    assert_msg(&m, "maps/room.map:6: ", &["map row has 0 cells"]);
}

#[test]
fn unknown_cell_character() {
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..x.\nG..S\n");
    assert_msg(&m, "maps/room.map:6: ", &["column 2", "'x'", "not a map cell"]);
    let m = map_err("type octile\nheight 1\nwidth 2\nmap\n#.\n");
    assert_msg(&m, "maps/room.map:5: ", &["column 0", "'#'"]);
}

#[test]
fn too_few_and_too_many_rows() {
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\n");
    assert_msg(&m, "maps/room.map:6: ", &["has 2 rows", "height 3"]);
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n");
    assert_msg(&m, "maps/room.map:4: ", &["has 0 rows", "height 3"]);
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n....\n");
    assert_msg(&m, "maps/room.map:8: ", &["more than the 3 map rows"]);
    // Trailing blank lines are not rows.
    assert!(parse_map("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n\n  \n", Path::new(MAP)).is_ok());
    let m = map_err("type octile\nheight 3\nwidth 4\nmap\n.@..\n..T.\nG..S\n\n....\n");
    assert_msg(&m, "maps/room.map:9: ", &["more than the 3 map rows"]);
}

// ---------------------------------------------------------------- scen refusals

#[test]
fn missing_version_line() {
    let m = scen_err(&format!("{}\n", row(0, 0, 3, 2)));
    assert_msg(&m, "scens/room-1.scen:1: ", &["expected 'version 1'", "room.map"]);
    let m = scen_err(&format!("\n\nversoin 1\n{}\n", row(0, 0, 3, 2)));
    assert_msg(&m, "scens/room-1.scen:3: ", &["expected 'version 1'", "'versoin 1'"]);
    for version in ["version 7", "version 2", "version 1 1", "version"] {
        let m = scen_err(&format!("{version}\n{}\n", row(0, 0, 3, 2)));
        assert_msg(&m, "scens/room-1.scen:1: ", &["expected 'version 1'", &format!("got '{version}'")]);
    }
    let m = scen_err("");
    assert_msg(&m, "scens/room-1.scen: ", &["empty scenario file"]);
    let m = scen_err("\n  \n");
    assert_msg(&m, "scens/room-1.scen: ", &["empty scenario file"]);
}

#[test]
fn wrong_field_count() {
    let m = scen_err("version 1\n0\troom.map\t4\t3\t0\t0\t3\t2\t5\n0\troom.map\t4\t3\t0\t0\t3\t2\n");
    assert_msg(&m, "scens/room-1.scen:3: ", &["expected 9 fields", "bucket map width", "found 8"]);
    let m = scen_err("version 1\n0\troom.map\t4\t3\t0\t0\t3\t2\t5\t7\n");
    assert_msg(&m, "scens/room-1.scen:2: ", &["expected 9 fields", "found 10"]);
}

#[test]
fn non_numeric_fields() {
    let cases = [
        ("x\troom.map\t4\t3\t0\t0\t3\t2\t5", &["field 1 (bucket)", "whole number", "'x'"][..]),
        ("0\troom.map\tfour\t3\t0\t0\t3\t2\t5", &["field 3 (width)", "'four'"][..]),
        ("0\troom.map\t4\t3\t0.5\t0\t3\t2\t5", &["field 5 (start_x)", "'0.5'"][..]),
        ("0\troom.map\t4\t3\t0\t-1\t3\t2\t5", &["field 6 (start_y)", "'-1'"][..]),
        ("0\troom.map\t4\t3\t0\t0\t?\t2\t5", &["field 7 (goal_x)", "'?'"][..]),
        ("0\troom.map\t4\t3\t0\t0\t3\tz\t5", &["field 8 (goal_y)", "'z'"][..]),
        ("0\troom.map\t4\t3\t0\t0\t3\t2\tabc", &["field 9 (optimal_length)", "non-negative number", "'abc'"][..]),
        ("0\troom.map\t4\t3\t0\t0\t3\t2\t-2", &["field 9 (optimal_length)", "'-2'"][..]),
        ("0\troom.map\t4\t3\t0\t0\t3\t2\tinf", &["field 9 (optimal_length)", "'inf'"][..]),
    ];
    for (r, words) in cases {
        let m = scen_err(&format!("version 1\n{}\n{r}\n", row(0, 0, 3, 2)));
        assert_msg(&m, "scens/room-1.scen:3: ", words);
    }
}

// ---------------------------------------------------------------- instance refusals

#[test]
fn start_or_goal_on_an_obstacle() {
    let m = instance_err(&scen(&[row(0, 0, 3, 2), row(1, 0, 0, 2)]), None);
    assert_msg(&m, "scens/room-1.scen:3: ", &["start (1,0)", "on an obstacle"]);
    let m = instance_err(&scen(&[row(0, 0, 2, 1)]), None);
    assert_msg(&m, "scens/room-1.scen:2: ", &["goal (2,1)", "on an obstacle"]);
}

#[test]
fn start_or_goal_outside_the_map() {
    let m = instance_err(&scen(&[row(4, 0, 3, 2)]), None);
    assert_msg(&m, "scens/room-1.scen:2: ", &["start (4,0)", "outside the 4x3 map"]);
    let m = instance_err(&scen(&[row(0, 0, 3, 2), row(2, 0, 0, 3)]), None);
    assert_msg(&m, "scens/room-1.scen:3: ", &["goal (0,3)", "outside the 4x3 map"]);
}

#[test]
fn scenario_for_another_map_size() {
    let m = instance_err("version 1\n0\troom.map\t5\t3\t0\t0\t3\t2\t5\n", None);
    assert_msg(&m, "scens/room-1.scen:2: ", &["scenario is for a 5x3 map", "the map is 4x3"]);
    let m = instance_err(&format!("version 1\n{}\n0\troom.map\t4\t4\t2\t0\t0\t2\t5\n", row(0, 0, 3, 2)), None);
    assert_msg(&m, "scens/room-1.scen:3: ", &["4x4 map", "the map is 4x3"]);
}

#[test]
fn two_agents_on_one_start_or_goal() {
    let m = instance_err(&scen(&[row(0, 0, 3, 2), row(2, 0, 0, 2), row(0, 0, 3, 0)]), None);
    assert_msg(&m, "scens/room-1.scen:4: ", &["start (0,0)", "also the start of line 2"]);
    let m = instance_err(&scen(&[row(0, 0, 3, 2), row(2, 0, 0, 2), row(3, 0, 0, 2)]), None);
    assert_msg(&m, "scens/room-1.scen:4: ", &["goal (0,2)", "also the goal of line 3"]);
}

#[test]
fn asking_for_more_agents_than_rows() {
    let text = scen(&[row(0, 0, 3, 2), row(2, 0, 0, 2), row(3, 0, 0, 0)]);
    // There is no single line to blame: the error names the file and counts.
    let m = instance_err(&text, Some(4));
    assert_msg(&m, "scens/room-1.scen: ", &["asked for 4 agents", "the scenario has 3 rows"]);
    let m = instance_err(&text, Some(0));
    assert_msg(&m, "scens/room-1.scen: ", &["asked for 0 agents"]);
    let m = instance_err("version 1\n", None);
    assert_msg(&m, "scens/room-1.scen: ", &["asked for 0 agents", "has 0 rows"]);
}

#[test]
fn goal_walled_off_from_its_start() {
    // (0,0) is shut in by the obstacles at (1,0) and (0,1).
    let walled = parse_map("type octile\nheight 3\nwidth 4\nmap\n.@..\n@...\n....\n", Path::new(MAP)).unwrap();
    let err = |rows: &[String]| {
        let entries = parse_scen(&scen(rows), Path::new(SCEN)).unwrap();
        instance_from_scen(&walled, &entries, None, Path::new(SCEN)).unwrap_err().to_string()
    };
    let m = err(&[row(3, 2, 2, 0), row(3, 0, 0, 0)]);
    assert_msg(&m, "scens/room-1.scen:3: ", &["agent 1 cannot reach its goal", "start (3,0)", "goal (0,0)"]);
    let m = err(&[row(0, 0, 3, 2)]);
    assert_msg(&m, "scens/room-1.scen:2: ", &["agent 0 cannot reach its goal", "start (0,0)", "goal (3,2)"]);
    // Shut in on its own goal is fine: there is nowhere it needs to go.
    let entries = parse_scen(&scen(&[row(0, 0, 0, 0), row(3, 2, 2, 0)]), Path::new(SCEN)).unwrap();
    assert!(instance_from_scen(&walled, &entries, None, Path::new(SCEN)).is_ok());
}

#[test]
fn scenario_naming_another_map() {
    let dir = temp_dir("map-names");
    let map = dir.join("room.map");
    let sc = dir.join("room.scen");
    std::fs::write(&map, ROOM).unwrap();
    let other = "0\tother.map\t4\t3\t2\t0\t0\t2\t4".to_string();
    std::fs::write(&sc, scen(&[row(0, 0, 3, 2), other])).unwrap();
    let e = read_instance(&map, &sc, None).unwrap_err().to_string();
    assert_msg(&e, &format!("{}:3: ", sc.display()), &["names map 'other.map'", "paired with 'room.map'"]);
    // Only the rows in use are checked, as for every other rule.
    assert!(read_instance(&map, &sc, Some(1)).is_ok());
    // A folder before the name, as some MovingAI scenarios have, is fine.
    std::fs::write(&sc, scen(&[row(0, 0, 3, 2).replace("room.map", "maps/room.map")])).unwrap();
    assert!(read_instance(&map, &sc, None).is_ok());
    std::fs::remove_dir_all(&dir).unwrap();
}
