//! Black-box tests of `cpl-actor render`: the animated SVG played in a real
//! headless Chromium, the PNG stills, the replayed collisions against the
//! environment's own counts, and the refusals of files that do not belong
//! to the instance.
//!
//! The browser test needs Chromium (`apt-get install -y chromium`); with
//! `CPL_SKIP_BROWSER=1` it is skipped instead of failing.

mod support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use cpl_actor::render::{CollisionKind, Episode, Style, agent_colour};
use support::{actor, ok, s, tmp};


/// A 6x4 world with one obstacle: agent 0 goes from (0,0) to (4,0) along
/// the top row, agent 1 from (2,1) down to (2,3).
const MAP: &str = "type octile\nheight 4\nwidth 6\nmap\n......\n......\n.....@\n......\n";
const SCEN: &str = "version 1\n0\t2_0.0_0.map\t6\t4\t0\t0\t4\t0\t4\n0\t2_0.0_0.map\t6\t4\t2\t1\t2\t3\t2\n";

/// Both agents walk straight to their goals; no collisions.
const WALK: &str = "agents=2\nmap_file=2_0.0_0.map\nsolver=hand\nsolved=1\nsoc=6\nmakespan=4\ncomp_time=0\n\
ca=0\nco=0\ntm=6\nseed=0\nstarts=(0,0),(2,1),\ngoals=(4,0),(2,3),\nsolution=\n\
0:(0,0),(2,1),\n1:(1,0),(2,2),\n2:(2,0),(2,3),\n3:(3,0),(2,3),\n4:(4,0),(2,3),\n";

/// Agent 1 steps up into (2,0) as agent 0 enters it: a vertex conflict in
/// the executed positions at timestep 2 (as a broken solver might write).
const CLASH: &str = "agents=2\nsolver=hand\nstarts=(0,0),(2,1),\ngoals=(4,0),(2,3),\nsolution=\n\
0:(0,0),(2,1),\n1:(1,0),(2,1),\n2:(2,0),(2,0),\n3:(3,0),(2,1),\n4:(4,0),(2,2),\n5:(4,0),(2,3),\n";

const CELL: u32 = 40;
const STEP_MS: u32 = 500;
const COLLISION: [u8; 3] = [0xe0, 0, 0];

/// Writes the world and the result `text`; returns (map, result).
fn world(dir: &Path, text: &str) -> (PathBuf, PathBuf) {
    let map = dir.join("2_0.0_0.map");
    std::fs::write(&map, MAP).unwrap();
    std::fs::write(dir.join("2_0.0_0.scen"), SCEN).unwrap();
    let result = dir.join("result.txt");
    std::fs::write(&result, text).unwrap();
    (map, result)
}

fn render_output(map: &Path, result: &Path, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["render", "--instance", s(map), "--result", s(result), "--out", s(out)];
    args.extend(extra);
    actor(&args)
}

fn render(map: &Path, result: &Path, out: &Path, extra: &[&str]) {
    let (cell, step) = (CELL.to_string(), STEP_MS.to_string());
    let args = [&["--cell", &cell, "--step-ms", &step], extra].concat();
    let out = render_output(map, result, out, &args);
    assert!(out.status.success(), "cpl-actor render failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// The error `cpl-actor render` stops with; it must stop, and not panic.
fn refused(map: &Path, result: &Path, out: &Path, extra: &[&str]) -> String {
    let output = render_output(map, result, out, extra);
    let err = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success(), "render {extra:?} of {} should be refused", result.display());
    assert!(!err.contains("panicked"), "{err}");
    err
}

/// An RGB image.
struct Image {
    width: usize,
    height: usize,
    rgb: Vec<[u8; 3]>,
}

fn decode_png(path: &Path) -> Image {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::normalize_to_color8());
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    assert!(channels >= 3, "{}: expected a colour image, got {:?}", path.display(), info.color_type);
    let rgb = buf[..info.buffer_size()].chunks(channels).map(|p| [p[0], p[1], p[2]]).collect();
    Image { width: info.width as usize, height: info.height as usize, rgb }
}

impl Image {
    /// Share of the pixels in the middle half of grid cell `(x, y)` (of a
    /// frame starting `left` pixels in) within 12 of `colour` per channel.
    fn share(&self, left: usize, (x, y): (usize, usize), colour: [u8; 3]) -> f64 {
        let c = CELL as usize;
        let band = Style::new(CELL, STEP_MS).unwrap().band() as usize;
        let (x0, y0) = (left + x * c + c / 4, band + y * c + c / 4);
        let mut hits = 0;
        for py in y0..y0 + c / 2 {
            for px in x0..x0 + c / 2 {
                assert!(
                    px < self.width && py < self.height,
                    "cell ({x},{y}) is outside the {}x{} image",
                    self.width,
                    self.height
                );
                let p = self.rgb[py * self.width + px];
                hits += p.iter().zip(colour).all(|(&a, b)| a.abs_diff(b) <= 12) as usize;
            }
        }
        hits as f64 / (c / 2 * c / 2) as f64
    }

    fn assert_agent(&self, what: &str, left: usize, agent: usize, cell: (usize, usize), present: bool) {
        let share = self.share(left, cell, agent_colour(agent));
        if present {
            assert!(
                share > 0.4,
                "{what}: agent {agent} should be in cell {cell:?}, only {share:.2} of it has its colour"
            );
        } else {
            assert!(
                share < 0.05,
                "{what}: agent {agent} should have left cell {cell:?}, {share:.2} of it has its colour"
            );
        }
    }
}

/// The Chromium to drive: `CPL_CHROMIUM`, else the first of the usual names
/// on PATH. `None` only with `CPL_SKIP_BROWSER=1`.
fn chromium() -> Option<PathBuf> {
    let named = std::env::var_os("CPL_CHROMIUM").map(PathBuf::from);
    let found = named.or_else(|| {
        let path = std::env::var_os("PATH")?;
        std::env::split_paths(&path)
            .flat_map(|dir| ["chromium", "chromium-browser", "google-chrome"].map(|name| dir.join(name)))
            .find(|p| p.is_file())
    });
    if found.is_none() && std::env::var("CPL_SKIP_BROWSER").as_deref() == Ok("1") {
        eprintln!("CPL_SKIP_BROWSER=1 and no Chromium: skipping the browser test");
        return None;
    }
    Some(found.expect(
        "the render browser test needs headless Chromium: install it (apt-get install -y chromium), point \
         CPL_CHROMIUM at it, or set CPL_SKIP_BROWSER=1 to skip this test",
    ))
}

/// A screenshot of `svg` with its animations paused at `ms`: the page holds
/// the SVG inline, so its script can reach the SVG's animation clock.
fn screenshot(browser: &Path, svg: &Path, ms: u32, dir: &Path) -> Image {
    let page = dir.join(format!("at-{ms}.html"));
    let shot = dir.join(format!("at-{ms}.png"));
    let markup = std::fs::read_to_string(svg).unwrap();
    let html = format!(
        "<!doctype html><html><body style=\"margin:0;background:#fff\">{markup}<script>\
         const svg = document.getElementsByTagName('svg')[0]; svg.pauseAnimations(); svg.setCurrentTime({});\
         </script></body></html>",
        ms as f64 / 1000.0
    );
    std::fs::write(&page, html).unwrap();
    let profile = dir.join(format!("profile-{ms}"));
    let mut child = Command::new(browser)
        .args(["--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars", "--force-device-scale-factor=1"])
        .arg("--window-size=400,300")
        .arg(format!("--user-data-dir={}", profile.display()))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", page.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", browser.display()));
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > Duration::from_secs(90) {
            let _ = child.kill();
            panic!("{} took over 90 s to take a screenshot", browser.display());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        status.success() && shot.is_file(),
        "{} made no screenshot of {} ({status})",
        browser.display(),
        page.display()
    );
    decode_png(&shot)
}

#[test]
fn the_animation_moves_agents_where_the_trajectory_says_in_chromium() {
    let Some(browser) = chromium() else { return };
    let dir = tmp("browser");
    let (map, result) = world(&dir, WALK);
    let svg = dir.join("walk.svg");
    render(&map, &result, &svg, &[]);
    // Timestep t is drawn exactly at t * STEP_MS.
    let start = screenshot(&browser, &svg, 0, &dir);
    let later = screenshot(&browser, &svg, 3 * STEP_MS, &dir);
    start.assert_agent("t=0", 0, 0, (0, 0), true);
    start.assert_agent("t=0", 0, 1, (2, 1), true);
    start.assert_agent("t=0", 0, 0, (3, 0), false);
    later.assert_agent("t=3", 0, 0, (3, 0), true);
    later.assert_agent("t=3", 0, 0, (0, 0), false);
    later.assert_agent("t=3", 0, 1, (2, 3), true);
    later.assert_agent("t=3", 0, 1, (2, 1), false);

    // The vertex conflict's cross shows at its step and not two steps on.
    let (map, result) = world(&dir, CLASH);
    let svg = dir.join("clash.svg");
    render(&map, &result, &svg, &[]);
    let during = screenshot(&browser, &svg, 2 * STEP_MS, &dir);
    let after = screenshot(&browser, &svg, 4 * STEP_MS, &dir);
    let (at, gone) = (during.share(0, (2, 0), COLLISION), after.share(0, (2, 0), COLLISION));
    assert!(at > 0.03, "the conflict at (2,0) should be marked at timestep 2: {at:.3} of the cell is red");
    assert_eq!(gone, 0.0, "the conflict mark should be gone at timestep 4");
}

#[test]
fn png_strip_shows_the_chosen_timesteps() {
    let dir = tmp("png");
    let (map, result) = world(&dir, WALK);
    let png = dir.join("strip.png");
    render(&map, &result, &dir.join("walk.svg"), &["--png", s(&png), "--at", "0,3"]);
    let strip = decode_png(&png);
    let frame = 6 * CELL as usize + CELL as usize / 2;
    assert_eq!(strip.width, frame + 6 * CELL as usize, "two frames and a gap");
    strip.assert_agent("frame t=0", 0, 0, (0, 0), true);
    strip.assert_agent("frame t=0", 0, 1, (2, 1), true);
    strip.assert_agent("frame t=3", frame, 0, (3, 0), true);
    strip.assert_agent("frame t=3", frame, 0, (0, 0), false);
    strip.assert_agent("frame t=3", frame, 1, (2, 3), true);
}

#[test]
fn replayed_collisions_match_the_environments_counts() {
    // Independent greedy agents collide; PIBT's moves never do.
    let dir = tmp("replay");
    let worlds = dir.join("worlds");
    ok(&[
        "generate",
        "--size",
        "10",
        "--density",
        "0.1",
        "--agents",
        "8",
        "--count",
        "3",
        "--seed",
        "5",
        "--out",
        s(&worlds),
    ]);
    let mut collided = 0;
    for policy in ["greedy", "pibt"] {
        let out = dir.join(policy);
        ok(&["eval", "--policy", policy, "--instances", s(&worlds), "--out", s(&out), "--max-steps", "64", "--quiet"]);
        for id in 0..3 {
            let name = format!("8_0.1_{id}");
            let (map, result) = (worlds.join(format!("{name}.map")), out.join(format!("{name}.txt")));
            let mut ep = Episode::load(&map, &result).unwrap();
            assert!(ep.collisions.is_empty(), "{policy} {name}: the executed positions have no conflicts");
            ep.replay().unwrap();
            let agents = ep.collisions.iter().filter(|c| c.kind != CollisionKind::Obstacle).count();
            let obstacles = ep.collisions.len() - agents;
            assert_eq!(agents.to_string(), ep.get("ca").unwrap(), "{policy} {name}: marks against ca=");
            assert_eq!(obstacles.to_string(), ep.get("co").unwrap(), "{policy} {name}: marks against co=");
            if policy == "pibt" {
                assert_eq!(agents, 0);
            }
            collided += agents;
            let svg = dir.join(format!("{policy}-{name}.svg"));
            render(&map, &result, &svg, &["--replay"]);
            let rings = std::fs::read_to_string(&svg).unwrap().matches("fill=\"none\" stroke=\"#e00000\"").count();
            assert_eq!(rings, ep.collisions.len(), "{policy} {name}: one ring per stopped agent");
        }
    }
    assert!(collided > 0, "greedy should have collided somewhere, or this test checks nothing");
}

#[test]
fn replay_refuses_a_trajectory_its_solver_did_not_write() {
    let dir = tmp("replay-refuses");
    let (map, result) = world(&dir, &CLASH.replace("solver=hand", "solver=pibt\nseed=3"));
    let err = refused(&map, &result, &dir.join("x.svg"), &["--replay"]);
    // PIBT walks agent 1 down at once; the file keeps it in place.
    assert!(err.contains("pibt with seed 3 puts agent 1 at (2,2) at timestep 1, the file at (2,1)"), "{err}");
}

#[test]
fn files_that_do_not_belong_to_the_instance_are_refused_with_file_and_line() {
    let dir = tmp("refusals");
    let cases: [(&str, String, &str); 8] = [
        ("agent count", WALK.replace("agents=2", "agents=3"), "result.txt:12: starts lists 2 cells, agents=3"),
        (
            "fewer agents",
            "agents=1\nstarts=(0,0),\ngoals=(4,0),\nsolution=\n0:(0,0),\n".to_string(),
            "result.txt: agents=1, but the instance",
        ),
        (
            "start",
            WALK.replace("starts=(0,0)", "starts=(1,0)"),
            "result.txt:12: agent 0's start is (1,0), the scenario gives (0,0)",
        ),
        ("goal", WALK.replace("goals=(4,0),(2,3)", "goals=(4,0),(2,2)"), "result.txt:13: agent 1's goal is (2,2)"),
        ("off the map", WALK.replace("4:(4,0)", "4:(6,0)"), "result.txt:19: agent 0 at (6,0) is outside the 6x4 map"),
        ("jump", WALK.replace("2:(2,0)", "2:(3,0)"), "result.txt:17: agent 0 jumps from (1,0) to (3,0)"),
        (
            "malformed",
            WALK.replace("3:(3,0),(2,3),", "3:(3,0)(2,"),
            "result.txt:18: expected cells as '(x,y),(x,y),...'",
        ),
        ("timestep", WALK.replace("3:(3,0)", "7:(3,0)"), "result.txt:18: expected timestep 3, got '7'"),
    ];
    for (what, text, expected) in cases {
        let (map, result) = world(&dir, &text);
        let err = refused(&map, &result, &dir.join("x.svg"), &[]);
        assert!(err.contains(expected), "{what}: expected '{expected}' in: {err}");
    }
    let (map, result) = world(&dir, WALK);
    std::fs::remove_file(dir.join("2_0.0_0.scen")).unwrap();
    assert!(refused(&map, &result, &dir.join("x.svg"), &[]).contains("has no scenario beside it"));
    let (map, result) = world(&dir, WALK);
    let png = dir.join("x.png");
    refused(&map, &result, &dir.join("x.svg"), &["--png", s(&png)]);
    let err = refused(&map, &result, &dir.join("x.svg"), &["--png", s(&png), "--at", "5"]);
    assert!(err.contains("--at 5: the episode has timesteps 0 to 4"), "{err}");
}
