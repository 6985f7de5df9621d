//! The process around an async command: the tokio runtime, tracing to stderr, cancellation
//! on SIGINT/SIGTERM, and the progress display. Shared by the command line and the demo
//! (neither borrows it from the other).

use anyhow::Result;
use tokio_util::sync::CancellationToken;

/// Logs to stderr, filtered by `KOMA_LOG` (default `info`); colour only on a terminal and
/// without `NO_COLOR`. A second call does nothing.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_env("KOMA_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none())
        .try_init();
}

/// The runtime every command runs on: one worker thread per core this process may use, up
/// to 64 — as many as a VMC input's default receive workers
/// ([`count`](crate::daemon::input::workers::count)`(0)`), so they run side by side. On one
/// core that is one thread: a second could only take turns with the first, and the
/// hand-overs cost it (`KOMA_BENCH_SPLIT=1` in docs/perf/2026-12-22.md: 500 performers held
/// on one core with one thread, a quarter lost with two).
pub fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(crate::daemon::input::workers::count(0))
        .enable_all()
        .build()?)
}

/// Cancels `token` on SIGINT or SIGTERM. The handlers are in place when this returns (it must
/// be called inside the runtime), so a signal that comes right after is not missed.
pub fn cancel_on_signals(token: CancellationToken) {
    let mut signals = StopSignals::new();
    tokio::spawn(async move {
        signals.recv().await;
        token.cancel();
    });
}

/// SIGINT and SIGTERM, listened for from the moment this is made (inside a runtime) until it
/// is dropped, so none that comes between two [`recv`](StopSignals::recv)s is missed. Where
/// those cannot be listened for, Ctrl-C.
pub struct StopSignals {
    #[cfg(unix)]
    unix: Option<(tokio::signal::unix::Signal, tokio::signal::unix::Signal)>,
}

impl Default for StopSignals {
    fn default() -> StopSignals {
        StopSignals::new()
    }
}

impl StopSignals {
    /// Must be called inside a runtime.
    pub fn new() -> StopSignals {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{signal, SignalKind};
            let unix = match (
                signal(SignalKind::interrupt()),
                signal(SignalKind::terminate()),
            ) {
                (Ok(int), Ok(term)) => Some((int, term)),
                _ => None,
            };
            StopSignals { unix }
        }
        #[cfg(not(unix))]
        StopSignals {}
    }

    /// The next SIGINT or SIGTERM.
    pub async fn recv(&mut self) {
        #[cfg(unix)]
        if let Some((int, term)) = &mut self.unix {
            tokio::select! {
                _ = int.recv() => {}
                _ = term.recv() => {}
            }
            return;
        }
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Progress of a long command on stderr: an indicatif bar redrawn in place when stderr is a
/// terminal; otherwise (a log file, CI) a plain line every [`PLAIN_EVERY`], so a 12 s replay
/// writes a couple of lines rather than a hundred.
pub struct ProgressOut {
    bar: Option<indicatif::ProgressBar>,
    last_plain: std::time::Instant,
}

/// How often a plain progress line is written when stderr is not a terminal.
pub const PLAIN_EVERY: std::time::Duration = std::time::Duration::from_secs(5);

impl ProgressOut {
    /// `total`: the length of the bar (`None`: unbounded, a spinner).
    pub fn new(total: Option<u64>) -> ProgressOut {
        ProgressOut::with_bar(|| {
            let (bar, template) = match total {
                Some(n) => (indicatif::ProgressBar::new(n), "{bar:30} {msg}"),
                None => (indicatif::ProgressBar::new_spinner(), "{spinner} {msg}"),
            };
            if let Ok(style) = indicatif::ProgressStyle::with_template(template) {
                bar.set_style(style);
            }
            bar
        })
    }

    /// With a bar of the caller's own look, made by `make` only when stderr is a terminal.
    pub fn with_bar(make: impl FnOnce() -> indicatif::ProgressBar) -> ProgressOut {
        use std::io::IsTerminal;
        ProgressOut {
            bar: std::io::stderr().is_terminal().then(make),
            last_plain: std::time::Instant::now(),
        }
    }

    /// The position and the line describing it.
    pub fn update(&mut self, position: u64, message: impl FnOnce() -> String) {
        self.update_lined(position, false, message, |m| m);
    }

    /// [`update`](ProgressOut::update), with the plain line (no terminal) written as
    /// `line(message)`, and written now if `last` whatever the time since the one before.
    pub fn update_lined(
        &mut self,
        position: u64,
        last: bool,
        message: impl FnOnce() -> String,
        line: impl FnOnce(String) -> String,
    ) {
        match &self.bar {
            Some(bar) => {
                bar.set_position(position);
                bar.set_message(message());
            }
            None if last || self.last_plain.elapsed() >= PLAIN_EVERY => {
                self.last_plain = std::time::Instant::now();
                eprintln!("{}", line(message()));
            }
            None => {}
        }
    }

    /// A line of its own on stderr (above the bar, which stays).
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.println(line),
            None => eprintln!("{line}"),
        }
    }

    /// Removes the bar (its final state is for the caller's summary to say).
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
