//! One shutdown signal, fanned out to every loop, threads and async tasks
//! alike (mini-redis's shape).

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// Cloned into every loop; [`Shutdown::trigger`] on any clone stops them
/// all. Threads wait with [`Shutdown::wait_timeout`], async tasks
/// `select!` on [`Shutdown::triggered`].
#[derive(Clone)]
pub struct Shutdown {
    inner: Arc<Inner>,
}

struct Inner {
    flag: Mutex<bool>,
    changed: Condvar,
    watch: tokio::sync::watch::Sender<bool>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Shutdown::new()
    }
}

impl std::fmt::Debug for Shutdown {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shutdown").field("triggered", &self.is_triggered()).finish()
    }
}

impl Shutdown {
    pub fn new() -> Shutdown {
        Shutdown {
            inner: Arc::new(Inner {
                flag: Mutex::new(false),
                changed: Condvar::new(),
                watch: tokio::sync::watch::Sender::new(false),
            }),
        }
    }

    /// Asks everything holding a clone to stop. Idempotent.
    pub fn trigger(&self) {
        let mut flag = self.inner.flag.lock().unwrap_or_else(|e| e.into_inner());
        *flag = true;
        self.inner.changed.notify_all();
        self.inner.watch.send_replace(true);
    }

    pub fn is_triggered(&self) -> bool {
        *self.inner.flag.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Sleeps until triggered or `timeout` passed; true if triggered.
    pub fn wait_timeout(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut flag = self.inner.flag.lock().unwrap_or_else(|e| e.into_inner());
        while !*flag {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            flag = self.inner.changed.wait_timeout(flag, deadline - now).unwrap_or_else(|e| e.into_inner()).0;
        }
        true
    }

    /// Triggers on the first SIGINT or SIGTERM (the process then stops as
    /// it would at its end: checkpointing, flushing); a second one exits
    /// at once. SIGQUIT keeps its default, an abrupt end (what the cluster
    /// test sends for a crash that leaves the restart policy on).
    pub fn on_signals(&self) -> std::io::Result<()> {
        use signal_hook::consts::{SIGINT, SIGTERM};
        let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
        let shutdown = self.clone();
        std::thread::Builder::new().name("signals".into()).spawn(move || {
            let mut seen = 0;
            for signal in signals.forever() {
                seen += 1;
                if seen > 1 {
                    std::process::exit(128 + signal);
                }
                tracing::info!(signal, "stopping (a second signal exits at once)");
                shutdown.trigger();
            }
        })?;
        Ok(())
    }

    /// Resolves once triggered.
    pub async fn triggered(&self) {
        let mut rx = self.inner.watch.subscribe();
        // Only fails if the sender is gone, and `self` holds it.
        let _ = rx.wait_for(|&t| t).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trigger_wakes_a_waiting_thread_and_an_async_task() {
        let s = Shutdown::new();
        assert!(!s.wait_timeout(Duration::from_millis(5)));
        let waiter = {
            let s = s.clone();
            std::thread::spawn(move || s.wait_timeout(Duration::from_secs(30)))
        };
        let rt = tokio::runtime::Builder::new_current_thread().enable_time().build().unwrap();
        let task = {
            let s = s.clone();
            rt.spawn(async move { s.triggered().await })
        };
        std::thread::sleep(Duration::from_millis(20));
        s.trigger();
        assert!(waiter.join().unwrap());
        rt.block_on(task).unwrap();
        assert!(s.is_triggered());
    }
}
