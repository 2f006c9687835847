//! What a person at a terminal sees of `cpl-learner train`: the run played
//! in a real terminal (tmux), its screen read back while it runs and after.
//! Needs `tmux` (`.ci/run` installs it).

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use support::{tiny_config, tmp};

/// A config of tiny worlds whose run takes a few seconds (its run folder is
/// `d/run`).
fn config(d: &Path) -> PathBuf {
    tiny_config(d, "c.toml", "stage1_episodes = 300\nstage2_episodes = 100\nstage3_episodes = 100", "").0
}

/// A tmux server of this test's own, with one window of `width` columns.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn start(name: &str, width: u16, command: &str) -> Tmux {
        let t = Tmux { socket: format!("cpl-test-{}-{name}", std::process::id()) };
        let size = (width.to_string(), "40".to_string());
        let status = t
            .cmd(&["new-session", "-d", "-x", &size.0, "-y", &size.1, "sh", "-c", command])
            .status()
            .expect("tmux runs (install it: apt-get install tmux; .ci/run does)");
        assert!(status.success(), "tmux new-session failed");
        t
    }

    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new("tmux");
        c.args(["-L", &self.socket, "-f", "/dev/null"]).args(args);
        c
    }

    /// The screen as text, wrapped lines joined (`-J`); with the
    /// scrollback if `history`, with colour codes if `escapes`.
    fn screen(&self, history: bool, escapes: bool) -> String {
        let mut args = vec!["capture-pane", "-p", "-J"];
        if history {
            args.extend(["-S", "-"]);
        }
        if escapes {
            args.push("-e");
        }
        let out = self.cmd(&args).output().unwrap();
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd(&["kill-server"]).status();
    }
}

/// A line of the progress bar: `stage N [===>  ] done/budget episodes ...`.
fn is_bar(line: &str) -> bool {
    line.starts_with("stage ") && line.contains("] ") && line.contains(" episodes")
}

/// A log line as the fmt layer writes it, `2026-...Z  INFO target: ...`,
/// or an indented line of a multi-line message (the banner).
fn is_log(line: &str) -> bool {
    if line.starts_with("  ") && !line.trim().is_empty() {
        return true;
    }
    let mut words = line.split_whitespace();
    let stamp = words.next().unwrap_or("");
    let level = words.next().unwrap_or("");
    stamp.len() > 20 && stamp.ends_with('Z') && ["TRACE", "DEBUG", "INFO", "WARN", "ERROR"].contains(&level)
}

fn nonblank(screen: &str) -> Vec<&str> {
    screen.lines().map(str::trim_end).filter(|l| !l.is_empty()).collect()
}

/// Plays a run at `width` columns; returns the screens seen while it ran
/// (bottom lines), and the whole history once it ended.
fn play(name: &str, width: u16) -> (Vec<String>, String, String) {
    let d = tmp(name);
    let command = format!(
        "RUST_LOG=info {} train --config {}; echo EXIT=$?; sleep 600",
        env!("CARGO_BIN_EXE_cpl-learner"),
        config(&d).display()
    );
    let tmux = Tmux::start(name, width, &command);
    let mut seen = Vec::new();
    let end = Instant::now() + Duration::from_secs(300);
    loop {
        let screen = tmux.screen(false, false);
        if screen.contains("EXIT=") {
            break;
        }
        assert!(Instant::now() < end, "the run did not end in 300 s:\n{screen}");
        seen.push(screen);
        std::thread::sleep(Duration::from_millis(100));
    }
    (seen, tmux.screen(true, false), tmux.screen(true, true))
}

#[test]
fn the_bar_sits_below_the_log_on_one_line_and_leaves_no_trace() {
    for width in [120u16, 50] {
        let (seen, history, coloured) = play(&format!("w{width}"), width);
        assert!(history.contains("EXIT=0"), "{history}");
        // While the run went, the bar was the bottom line, one line wide
        // (the message is cut to the width, never wrapped), with the
        // message in full when the terminal is wide enough.
        let bars: Vec<&str> = seen.iter().filter_map(|s| nonblank(s).last().copied()).filter(|l| is_bar(l)).collect();
        assert!(bars.len() >= 5, "the bar was seen {} times at width {width}", bars.len());
        for s in &seen {
            let lines = nonblank(s);
            for (i, l) in lines.iter().enumerate() {
                assert!(!is_bar(l) || i + 1 == lines.len(), "a bar above the bottom line at width {width}:\n{s}");
            }
        }
        for b in &bars {
            assert!(b.chars().count() <= width as usize, "a bar wider than {width} columns: {b}");
        }
        for stage in 1..=3 {
            assert!(bars.iter().any(|b| b.starts_with(&format!("stage {stage} ["))), "no bar of stage {stage}");
        }
        if width >= 100 {
            assert!(bars.iter().any(|b| b.contains(" success ") && b.ends_with(" left")), "{bars:#?}");
        }
        // After the run: no bar anywhere in the scrollback, and every line
        // before the summary is a whole log line (no bar fragments in it).
        let lines = nonblank(&history);
        assert!(!lines.iter().any(|l| is_bar(l) || l.contains("episodes  success")), "bar left behind:\n{history}");
        let logged: Vec<&&str> = lines.iter().take_while(|l| !l.starts_with("# ") && !l.starts_with("EXIT=")).collect();
        assert!(logged.len() >= 5, "{history}");
        for l in &logged {
            assert!(is_log(l), "not a whole log line at width {width}: {l:?}\n{history}");
        }
        assert!(logged.iter().any(|l| l.contains("the curriculum is finished")), "{history}");
        assert!(!history.contains("has not answered"), "a normal end warns of unanswered episodes:\n{history}");
        // Colour for the person at the terminal.
        assert!(coloured.contains("\u{1b}["), "no colour codes at a terminal");
    }
}

#[test]
fn off_a_terminal_there_is_no_bar_and_no_colour() {
    let d = tmp("pipe");
    let out = Command::new(env!("CARGO_BIN_EXE_cpl-learner"))
        .args(["train", "--config", config(&d).to_str().unwrap()])
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(!err.contains('\u{1b}'), "colour codes off a terminal:\n{err}");
    assert!(!err.contains("episodes  success") && !err.contains("\r"), "a bar off a terminal:\n{err}");
    let lines = nonblank(&err);
    assert!(lines.len() >= 5 && lines.iter().all(|l| is_log(l)), "{err}");
    assert!(lines.iter().any(|l| l.contains("stage_episodes=") || l.contains("stage ended")), "{err}");
    // The run's curves as a picture: every panel drawn, CA included.
    let run = d.join("run");
    let plot = Command::new(env!("CARGO_BIN_EXE_cpl-learner")).arg("plot").arg(&run).output().unwrap();
    assert!(plot.status.success(), "{}", String::from_utf8_lossy(&plot.stderr));
    let svg = std::fs::read_to_string(run.join("curves.svg")).unwrap();
    assert_eq!(svg.matches(r#"class="panel""#).count(), 10);
    assert_eq!(svg.matches(r#"<polyline class="curve" data-curve="run""#).count(), 10, "a line in every panel");
    assert!(svg.matches(r#"class="stage""#).count() >= 2 * 2, "stages 2 and 3 marked in both SR panels at least");
    let missing = Command::new(env!("CARGO_BIN_EXE_cpl-learner")).args(["plot", "/nonexistent/run"]).output().unwrap();
    let e = String::from_utf8_lossy(&missing.stderr);
    assert!(!missing.status.success() && e.contains("cannot read /nonexistent/run"), "{e}");
}
