//! What a person at a terminal sees of a training run: a progress bar of
//! the current stage under the log lines. Off the terminal (a log file, a
//! container) there is no bar and the log lines alone carry the totals.

use std::io::Write;
use std::sync::OnceLock;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

static BAR: OnceLock<Option<ProgressBar>> = OnceLock::new();

/// The bar, if stderr is a terminal (made on first use, hidden until a
/// stage sets its length).
pub fn bar() -> Option<&'static ProgressBar> {
    BAR.get_or_init(|| {
        std::io::IsTerminal::is_terminal(&std::io::stderr()).then(|| {
            let bar = ProgressBar::with_draw_target(Some(0), ProgressDrawTarget::stderr());
            bar.set_style(
                ProgressStyle::with_template("{prefix} [{bar:20}] {pos}/{len} episodes  {wide_msg}")
                    .expect("a valid template")
                    .progress_chars("=> "),
            );
            bar
        })
    })
    .as_ref()
}

/// Sets the bar to stage `stage`: `done` of `budget` episodes, with the
/// message `msg` makes (only called when there is a bar: the loop calls
/// this on every pass).
pub fn show(stage: u8, done: u64, budget: u64, msg: impl FnOnce() -> String) {
    if let Some(bar) = bar() {
        bar.set_prefix(format!("stage {stage}"));
        bar.set_length(budget);
        bar.set_position(done.min(budget));
        bar.set_message(msg());
    }
}

/// Takes the bar off the screen (the run has ended).
pub fn finish() {
    if let Some(bar) = bar() {
        bar.finish_and_clear();
    }
}

/// A [`tracing_subscriber::fmt::MakeWriter`] for stderr that lifts the bar
/// out of the way of each log line.
#[derive(Clone, Copy, Default)]
pub struct Stderr;

impl Write for Stderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match BAR.get().and_then(Option::as_ref) {
            Some(bar) => bar.suspend(|| std::io::stderr().write_all(buf)).map(|()| buf.len()),
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Stderr {
    type Writer = Stderr;

    fn make_writer(&'a self) -> Stderr {
        Stderr
    }
}
