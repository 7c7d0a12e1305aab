//! A stop asked for from outside: SIGINT (Ctrl-C), SIGTERM (`kill`, `timeout N`) or
//! SIGHUP (the terminal went away). The signal only sets a flag ([`requested`]); every
//! wait of a run looks at it at least every [`crate::services::qos::LIVENESS_PERIOD`]
//! ([`check`]) and ends with the signal's status (128 + its number: 130, 143, 129),
//! so that the monitor still writes its partial report and every process drops its
//! iceoryx2 resources on the way out.
//!
//! A backstop ([`install`]'s argument) ends the process with the same status if it has
//! not ended by itself that long after the first signal (a computation that cannot
//! look at the flag, such as one SDP solve): the bound a caller of `kill` can count on.

use core::time::Duration;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::OnceLock;

use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};

use crate::exit::{ExitStatus, Failure};

/// The signals that ask for a stop.
pub const SIGNALS: [i32; 3] = [SIGINT, SIGTERM, SIGHUP];

/// The first stop signal received (0: none).
static STOP: AtomicUsize = AtomicUsize::new(0);
static INSTALLED: OnceLock<()> = OnceLock::new();

/// Catch the stop signals (once per process; later calls do nothing). With a
/// backstop, the process exits with the signal's status that long after the first
/// signal if it is still running.
pub fn install(backstop: Option<Duration>) -> std::io::Result<()> {
    if INSTALLED.get().is_some() {
        return Ok(());
    }
    for sig in SIGNALS {
        signal_hook::flag::register_usize(sig, &STOP, sig as usize)?;
    }
    if let Some(after) = backstop {
        let mut signals = signal_hook::iterator::Signals::new(SIGNALS)?;
        std::thread::Builder::new()
            .name("stop-backstop".into())
            .spawn(move || {
                if let Some(sig) = signals.forever().next() {
                    std::thread::sleep(after);
                    std::process::exit(status_of(sig).code());
                }
            })?;
    }
    let _ = INSTALLED.set(());
    Ok(())
}

/// The stop signal received, if any.
pub fn requested() -> Option<i32> {
    match STOP.load(Ordering::SeqCst) {
        0 => None,
        s => Some(s as i32),
    }
}

/// Ask this process to stop as if `sig` had arrived (a caller that learned of a stop
/// another way).
pub fn request(sig: i32) {
    let _ = STOP.compare_exchange(0, sig as usize, Ordering::SeqCst, Ordering::SeqCst);
}

/// The exit status of a stop by `sig`.
pub fn status_of(sig: i32) -> ExitStatus {
    match sig {
        SIGINT => ExitStatus::Interrupted,
        SIGHUP => ExitStatus::HungUp,
        _ => ExitStatus::Terminated,
    }
}

/// `SIGINT`, `SIGTERM`, `SIGHUP` or `signal N`.
pub fn name(sig: i32) -> String {
    match sig {
        SIGINT => "SIGINT".into(),
        SIGTERM => "SIGTERM".into(),
        SIGHUP => "SIGHUP".into(),
        n => format!("signal {n}"),
    }
}

/// The failure of a process stopped by `sig` while it was `doing` something.
pub fn failure(sig: i32, doing: &str) -> Failure {
    Failure::new(
        status_of(sig),
        format!("stopped by {} while {doing}", name(sig)),
    )
}

/// Err when a stop was asked for (see [`failure`]).
pub fn check(doing: &str) -> Result<(), Failure> {
    match requested() {
        Some(sig) => Err(failure(sig, doing)),
        None => Ok(()),
    }
}

/// Run `work` on a thread of its own and wait for it, looking for a stop every
/// 50 ms: a long computation that cannot look at the flag itself (one SDP solve)
/// then ends its process's wait at once; the thread is left behind (the process is
/// about to exit).
pub fn unless_stopped<T: Send + 'static>(
    doing: &str,
    work: impl FnOnce() -> T + Send + 'static,
) -> Result<T, Failure> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("stoppable".into())
        .spawn(move || {
            let _ = tx.send(work());
        })
        .map_err(|e| Failure::new(ExitStatus::Failure, format!("start a thread: {e}")))?;
    loop {
        check(doing)?;
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(v) => return Ok(v),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                return Err(Failure::new(
                    ExitStatus::Failure,
                    format!("the thread {doing} panicked"),
                ))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_stop_signal_has_its_shell_status() {
        assert_eq!(status_of(SIGINT).code(), 130);
        assert_eq!(status_of(SIGTERM).code(), 143);
        assert_eq!(status_of(SIGHUP).code(), 129);
        for sig in SIGNALS {
            assert_eq!(status_of(sig).code(), 128 + sig);
            assert!(!status_of(sig).is_cause());
        }
        let f = failure(SIGTERM, "waiting for the plan");
        assert_eq!(f.status, ExitStatus::Terminated);
        assert_eq!(f.message, "stopped by SIGTERM while waiting for the plan");
    }

    /// A real SIGTERM to this process sets the flag (and kills nothing: the handler
    /// replaces the default action).
    #[test]
    fn a_signal_sets_the_flag_and_check_fails_with_its_status() {
        install(None).unwrap();
        // SAFETY: raise(3) sends a signal to this thread; the handler installed above
        // only stores a number.
        unsafe {
            libc::raise(SIGTERM);
        }
        assert_eq!(requested(), Some(SIGTERM));
        let e = check("testing").unwrap_err();
        assert_eq!(e.status.code(), 143);
        // The first signal is kept.
        request(SIGINT);
        assert_eq!(requested(), Some(SIGTERM));
    }
}
