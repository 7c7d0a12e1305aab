//! The launcher's live view, drawn: what `klguard run` shows while the processes work.
//! Which lines the children write and what each shows is `klguard_ipc::progress`;
//! here only the drawing. On a terminal (and `TERM` not `dumb`) indicatif owns the
//! bottom of the screen: a spinner with the elapsed time while the SDP runs, then a
//! bar over the Monte Carlo's nodes, every other line printed above the bars, which
//! are cleared when done. Otherwise plain lines on stderr, no escape codes.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use klguard_ipc::progress::{self, Show};

/// Where relayed lines go: through indicatif when live, plain stderr otherwise.
#[derive(Clone)]
pub struct View {
    multi: Option<MultiProgress>,
}

impl View {
    /// Live when the launcher's stderr is a terminal that can take cursor control.
    pub fn detect() -> View {
        let live =
            std::io::stderr().is_terminal() && std::env::var_os("TERM").is_none_or(|t| t != "dumb");
        View {
            multi: live.then(|| MultiProgress::with_draw_target(ProgressDrawTarget::stderr())),
        }
    }

    /// Print one line (above the bars when live).
    pub fn line(&self, s: &str) {
        match &self.multi {
            Some(m) => m.suspend(|| crate::err_line(format_args!("{s}"))),
            None => crate::err_line(format_args!("{s}")),
        }
    }

    /// The relay of one child.
    pub fn relay(&self, name: &'static str) -> Relay {
        Relay {
            view: self.clone(),
            state: progress::Relay::new(name, self.multi.is_some()),
            bar: None,
        }
    }
}

/// Draws one child's stderr lines; owns that child's bar.
pub struct Relay {
    view: View,
    state: progress::Relay,
    bar: Option<ProgressBar>,
}

fn style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template).expect("a valid template")
}

impl klguard_ipc::launch::LineSink for Relay {
    fn line(&mut self, line: &str) {
        match (self.state.line(line), &self.view.multi) {
            (Show::Line(s), _) => self.view.line(&s),
            (Show::Spinner(label), Some(m)) => {
                let bar = m.add(ProgressBar::new_spinner());
                bar.set_style(style("{spinner} {msg} {elapsed_precise}"));
                bar.set_message(label);
                bar.enable_steady_tick(Duration::from_millis(100));
                self.close();
                self.bar = Some(bar);
            }
            (Show::Bar { label, done, total }, Some(m)) => {
                let bar = self.bar.get_or_insert_with(|| {
                    let bar = m.add(ProgressBar::new(total));
                    let t = "{msg} [{bar:30}] {pos:>4}/{len} nodes {elapsed_precise} eta {eta}";
                    bar.set_style(style(t).progress_chars("=> "));
                    bar.set_message(label);
                    bar
                });
                bar.set_position(done);
                if done == total {
                    self.close();
                }
            }
            (Show::Clear, _) => self.close(),
            _ => {}
        }
    }

    /// Clear this child's bar (done, or the child exited).
    fn close(&mut self) {
        if let Some(b) = self.bar.take() {
            b.finish_and_clear();
        }
    }
}
