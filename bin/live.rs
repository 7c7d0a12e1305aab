//! The launcher's live view: what `klguard run` shows while the three processes work.
//!
//! Design. The children's stderr reaches the user only through the launcher's pipes,
//! so no child ever sees a terminal and none draws anything. Instead the launcher
//! sets `KLGUARD_PROGRESS=1` on them and they emit plain lines:
//!
//! - `klguard-guidance: progress solve start` / `... end` around the SDP solve;
//! - `klguard-truth: progress montecarlo <done>/<total>` at every 5 % of the nodes
//!   (or after 250 ms without one, and always the last node), from the engine's
//!   progress callback;
//! - `klguard-monitor: table <line>`: the per-node table (header and legend once,
//!   one row per node, the summary at the end), 80 columns.
//!
//! The launcher alone decides how to show them, from whether ITS stderr is a
//! terminal (and `TERM` is not `dumb`):
//!
//! - terminal: indicatif owns the bottom of the screen: a spinner with the elapsed
//!   time while the SDP runs, then a bar over the Monte Carlo's nodes; every other
//!   line (logs, table rows) is printed above the bars, which are cleared when done;
//! - not a terminal: plain lines only, no escape codes, no carriage returns; the
//!   solve draws nothing (guidance logs its start and its status line) and the Monte
//!   Carlo prints one line as it passes each quarter (25 %, 50 %, 75 %, 100 %).
//!
//! In both modes table lines are printed without the process prefix (so they keep
//! their 80 columns); any other line keeps its prefix, as before. A child started on
//! its own (without the launcher) emits no progress lines and prefixed table lines.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::TABLE_MARK;

/// Where relayed lines go: through indicatif when live, plain stderr otherwise.
#[derive(Clone)]
pub struct View {
    multi: Option<MultiProgress>,
    /// Tests: collect the plain lines instead of printing them.
    #[cfg(test)]
    captured: Option<std::sync::Arc<std::sync::Mutex<Vec<String>>>>,
}

impl View {
    /// Live when the launcher's stderr is a terminal that can take cursor control.
    pub fn detect() -> View {
        let live =
            std::io::stderr().is_terminal() && std::env::var_os("TERM").is_none_or(|t| t != "dumb");
        View {
            multi: live.then(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr())),
            #[cfg(test)]
            captured: None,
        }
    }

    /// Print one line (above the bars when live).
    pub fn line(&self, s: &str) {
        #[cfg(test)]
        if let Some(c) = &self.captured {
            c.lock().unwrap().push(s.to_string());
            return;
        }
        match &self.multi {
            Some(m) => m.suspend(|| crate::err_line(format_args!("{s}"))),
            None => crate::err_line(format_args!("{s}")),
        }
    }

    /// The relay state of one child.
    pub fn relay(&self, name: &'static str) -> Relay {
        Relay {
            view: self.clone(),
            name,
            bar: None,
            quarter: 0,
        }
    }
}

/// Turns one child's stderr lines into output; owns that child's bar.
pub struct Relay {
    view: View,
    name: &'static str,
    bar: Option<ProgressBar>,
    /// Not live: the last quarter of the Monte Carlo already printed.
    quarter: usize,
}

impl Relay {
    pub fn line(&mut self, line: &str) {
        let own = format!("{}: ", self.name);
        match line.strip_prefix(&own) {
            Some(body) if body.starts_with(TABLE_MARK) => {
                self.view.line(&body[TABLE_MARK.len()..]);
            }
            Some(body) if body.starts_with("progress ") => {
                if !self.progress(&body["progress ".len()..]) {
                    self.view.line(line);
                }
            }
            // A child that prefixes its own lines keeps them as they are.
            _ if line.starts_with(self.name) && line[self.name.len()..].starts_with(':') => {
                self.view.line(line)
            }
            _ => self.view.line(&format!("{}: {line}", self.name)),
        }
    }

    /// Handle `<task> start|end|<done>/<total>`; false when it is not one.
    fn progress(&mut self, rest: &str) -> bool {
        let Some((task, what)) = rest.split_once(' ') else {
            return false;
        };
        match what {
            "start" => {
                if let Some(m) = &self.view.multi {
                    let bar = m.add(ProgressBar::new_spinner());
                    bar.set_style(
                        ProgressStyle::with_template("{spinner} {msg} {elapsed_precise}")
                            .expect("a valid template"),
                    );
                    bar.set_message(label(task));
                    bar.enable_steady_tick(Duration::from_millis(100));
                    self.close();
                    self.bar = Some(bar);
                }
                true
            }
            "end" => {
                self.close();
                true
            }
            counts => {
                let Some((done, total)) = counts
                    .split_once('/')
                    .and_then(|(d, t)| Some((d.parse::<u64>().ok()?, t.parse::<u64>().ok()?)))
                else {
                    return false;
                };
                if total == 0 || done > total {
                    return false;
                }
                match &self.view.multi {
                    Some(m) => {
                        let bar = self.bar.get_or_insert_with(|| {
                            let bar = m.add(ProgressBar::new(total));
                            bar.set_style(
                                ProgressStyle::with_template(
                                    "{msg} [{bar:30}] {pos:>4}/{len} nodes {elapsed_precise} \
                                     eta {eta}",
                                )
                                .expect("a valid template")
                                .progress_chars("=> "),
                            );
                            bar.set_message(label(task));
                            bar
                        });
                        bar.set_position(done);
                        if done == total {
                            self.close();
                        }
                    }
                    None => {
                        let q = (done * 4 / total) as usize;
                        if q > self.quarter {
                            self.quarter = q;
                            self.view.line(&format!(
                                "{}: {} {done}/{total} nodes ({} %)",
                                self.name,
                                label(task),
                                done * 100 / total
                            ));
                        }
                    }
                }
                true
            }
        }
    }

    /// Clear this child's bar (done, or the child exited).
    pub fn close(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}

impl klguard_ipc::launch::LineSink for Relay {
    fn line(&mut self, line: &str) {
        Relay::line(self, line);
    }
    fn close(&mut self) {
        Relay::close(self);
    }
}

fn label(task: &str) -> String {
    match task {
        "solve" => "solving the covariance-steering SDP".into(),
        "montecarlo" => "Monte Carlo".into(),
        other => other.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    fn plain() -> (View, Arc<Mutex<Vec<String>>>) {
        let c = Arc::new(Mutex::new(Vec::new()));
        let v = View {
            multi: None,
            captured: Some(c.clone()),
        };
        (v, c)
    }

    #[test]
    fn plain_view_prints_quarters_table_verbatim_and_prefixes_the_rest() {
        let (v, c) = plain();
        let mut truth = v.relay("klguard-truth");
        let mut mon = v.relay("klguard-monitor");
        let mut guid = v.relay("klguard-guidance");
        guid.line("klguard-guidance: progress solve start");
        guid.line("klguard-guidance: progress solve end");
        for d in 1..=150 {
            truth.line(&format!("klguard-truth: progress montecarlo {d}/150"));
        }
        mon.line("klguard-monitor: table    0   0.00       0 5.5e-03");
        mon.line("klguard-monitor: report written");
        mon.line("an unprefixed line");
        truth.line("klguard-truth: progress montecarlo 7/0");
        truth.close();
        let got = c.lock().unwrap().clone();
        // Quarters of 150 nodes are first reached at ceil(150 q / 4).
        let quarters: Vec<&String> = got.iter().filter(|l| l.contains("Monte Carlo")).collect();
        let want: Vec<String> = [(38, 25), (75, 50), (113, 75), (150, 100)]
            .iter()
            .map(|(d, p)| format!("klguard-truth: Monte Carlo {d}/150 nodes ({p} %)"))
            .collect();
        assert_eq!(quarters, want.iter().collect::<Vec<_>>());
        assert!(got.contains(&"   0   0.00       0 5.5e-03".to_string()));
        assert!(got.contains(&"klguard-monitor: report written".to_string()));
        assert!(got.contains(&"klguard-monitor: an unprefixed line".to_string()));
        // A malformed progress line is shown, not swallowed.
        assert!(got.contains(&"klguard-truth: progress montecarlo 7/0".to_string()));
        assert_eq!(got.len(), 8, "{got:#?}");
        assert!(got.iter().all(|l| !l.contains('\r') && !l.contains('\x1b')));
    }
}
