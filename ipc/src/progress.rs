//! The launcher's live view, less the drawing: the lines a child writes for it, and
//! what one child's relayed lines make the view show.
//!
//! The children's stderr reaches the user only through the launcher's pipes, so no
//! child ever sees a terminal and none draws anything. Instead the launcher sets
//! [`PROGRESS_ENV`]`=1` on them and they emit plain lines ([`progress_line`],
//! [`table_line`]):
//!
//! - `klguard-guidance: progress solve start` / `... end` around the SDP solve;
//! - `klguard-truth: progress montecarlo <done>/<total>` as the Monte Carlo passes
//!   nodes;
//! - `klguard-monitor: table <line>`: the per-node table, 80 columns.
//!
//! The launcher alone decides how to show them, from whether its stderr is a terminal
//! ([`Relay::new`]'s `live`). Live: a spinner while a task with a start and an end
//! runs, a bar over the counted one, every other line printed above them. Not live:
//! plain lines only, the start and end of a task draw nothing, and a counted task
//! prints one line as it passes each quarter (25 %, 50 %, 75 %, 100 %). In both modes
//! table lines are shown without the process prefix (they keep their 80 columns);
//! any other line keeps its prefix, or gets the child's name when it has none. A
//! malformed progress line is shown as it came, never swallowed.

use std::fmt;

/// Set to `1` by the launcher on its children: emit progress lines for it.
pub const PROGRESS_ENV: &str = "KLGUARD_PROGRESS";

/// Marker of the monitor's table lines, after the process prefix.
pub const TABLE_MARK: &str = "table ";

const PROGRESS_MARK: &str = "progress ";

/// One progress line: `<process>: progress <task> <what>`, where `what` is `start`,
/// `end` or `<done>/<total>`.
pub fn progress_line(process: &str, task: &str, what: fmt::Arguments<'_>) -> String {
    format!("{process}: {PROGRESS_MARK}{task} {what}")
}

/// One line of the per-node table, marked so that the launcher shows it verbatim.
pub fn table_line(process: &str, line: &str) -> String {
    format!("{process}: {TABLE_MARK}{line}")
}

/// What one relayed line makes the view do.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Show {
    /// Print this line (above the bars when live).
    Line(String),
    /// Live: replace this child's bar by a spinner with this label.
    Spinner(String),
    /// Live: this child's bar (made over `total` if it has none) at `done`; done
    /// when `done == total`.
    Bar {
        label: String,
        done: u64,
        total: u64,
    },
    /// Clear this child's bar, if it has one.
    Clear,
    /// Nothing to show.
    Nothing,
}

/// The relay state of one child: its name, the mode, the last quarter printed.
#[derive(Debug, Clone)]
pub struct Relay {
    name: String,
    live: bool,
    quarter: u64,
}

impl Relay {
    /// The relay of the child named `name` (the prefix of its lines); `live`: the
    /// launcher draws bars.
    pub fn new(name: &str, live: bool) -> Relay {
        Relay {
            name: name.to_string(),
            live,
            quarter: 0,
        }
    }

    /// What one line of the child's stderr shows.
    pub fn line(&mut self, line: &str) -> Show {
        let own = format!("{}: ", self.name);
        match line.strip_prefix(&own) {
            Some(body) if body.starts_with(TABLE_MARK) => {
                Show::Line(body[TABLE_MARK.len()..].to_string())
            }
            Some(body) if body.starts_with(PROGRESS_MARK) => self
                .progress(&body[PROGRESS_MARK.len()..])
                .unwrap_or_else(|| Show::Line(line.to_string())),
            // A child that prefixes its own lines keeps them as they are.
            _ if line.starts_with(&self.name) && line[self.name.len()..].starts_with(':') => {
                Show::Line(line.to_string())
            }
            _ => Show::Line(format!("{}: {line}", self.name)),
        }
    }

    /// `<task> start|end|<done>/<total>`; None when it is not one.
    fn progress(&mut self, rest: &str) -> Option<Show> {
        let (task, what) = rest.split_once(' ')?;
        let shown = match (what, self.live) {
            ("start", true) => Show::Spinner(label(task)),
            ("end", true) => Show::Clear,
            ("start" | "end", false) => Show::Nothing,
            (counts, live) => {
                let (done, total) = counts.split_once('/')?;
                let (done, total) = (done.parse::<u64>().ok()?, total.parse::<u64>().ok()?);
                if total == 0 || done > total {
                    return None;
                }
                let quarter = done * 4 / total;
                if live {
                    Show::Bar {
                        label: label(task),
                        done,
                        total,
                    }
                } else if quarter > self.quarter {
                    self.quarter = quarter;
                    Show::Line(format!(
                        "{}: {} {done}/{total} nodes ({} %)",
                        self.name,
                        label(task),
                        done * 100 / total
                    ))
                } else {
                    Show::Nothing
                }
            }
        };
        Some(shown)
    }
}

/// The words shown for a task.
pub fn label(task: &str) -> String {
    match task {
        "solve" => "solving the covariance-steering SDP".into(),
        "montecarlo" => "Monte Carlo".into(),
        other => other.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shown(relay: &mut Relay, lines: &[String]) -> Vec<Show> {
        lines
            .iter()
            .map(|l| relay.line(l))
            .filter(|s| *s != Show::Nothing)
            .collect()
    }

    /// Not live: quarters, the table verbatim, prefixes kept or added, a malformed
    /// progress line shown; no escape codes or carriage returns anywhere.
    #[test]
    fn plain_view_prints_quarters_table_verbatim_and_prefixes_the_rest() {
        let mut guid = Relay::new("klguard-guidance", false);
        let args = |t| progress_line("klguard-guidance", "solve", format_args!("{t}"));
        assert_eq!(shown(&mut guid, &[args("start"), args("end")]), []);
        let mut truth = Relay::new("klguard-truth", false);
        let lines: Vec<String> = (1..=150)
            .map(|d| progress_line("klguard-truth", "montecarlo", format_args!("{d}/150")))
            .collect();
        // Quarters of 150 nodes are first reached at ceil(150 q / 4).
        let want: Vec<Show> = [(38, 25), (75, 50), (113, 75), (150, 100)]
            .iter()
            .map(|(d, p)| Show::Line(format!("klguard-truth: Monte Carlo {d}/150 nodes ({p} %)")))
            .collect();
        assert_eq!(shown(&mut truth, &lines), want);
        let bad = "klguard-truth: progress montecarlo 7/0";
        assert_eq!(truth.line(bad), Show::Line(bad.into()));
        let mut mon = Relay::new("klguard-monitor", false);
        let row = "   0   0.00       0 5.5e-03";
        assert_eq!(
            mon.line(&table_line("klguard-monitor", row)),
            Show::Line(row.into())
        );
        let own = "klguard-monitor: report written";
        assert_eq!(mon.line(own), Show::Line(own.into()));
        assert_eq!(
            mon.line("an unprefixed line"),
            Show::Line("klguard-monitor: an unprefixed line".into())
        );
        for l in want {
            let Show::Line(l) = l else { unreachable!() };
            assert!(!l.contains('\r') && !l.contains('\x1b'));
        }
    }

    /// Live: a spinner for the solve, a bar at every count, the bar cleared at the end.
    #[test]
    fn live_view_spins_then_counts() {
        let mut guid = Relay::new("klguard-guidance", true);
        let solve = |t| progress_line("klguard-guidance", "solve", format_args!("{t}"));
        assert_eq!(
            guid.line(&solve("start")),
            Show::Spinner("solving the covariance-steering SDP".into())
        );
        assert_eq!(guid.line(&solve("end")), Show::Clear);
        let mut truth = Relay::new("klguard-truth", true);
        for d in [1, 2, 150] {
            let l = progress_line("klguard-truth", "montecarlo", format_args!("{d}/150"));
            assert_eq!(
                truth.line(&l),
                Show::Bar {
                    label: "Monte Carlo".into(),
                    done: d,
                    total: 150
                }
            );
        }
        let over = "klguard-truth: progress montecarlo 151/150";
        assert_eq!(truth.line(over), Show::Line(over.into()));
    }
}
