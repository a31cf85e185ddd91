//! Progress bars on the terminal for the libraries' long work.

use indicatif::{ProgressBar, ProgressStyle};
use manydepth_train::Progress;

/// Draws one bar per task on stderr (hidden when stderr is not a terminal).
#[derive(Default)]
pub struct Bar {
    bar: Option<ProgressBar>,
}

impl Bar {
    /// A task of `total` units begins; `what` names it.
    pub fn start(&mut self, what: &str, total: u64) {
        let style = ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}}  {{per_sec}}  eta {{eta}}  {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar());
        self.bar = Some(ProgressBar::new(total).with_style(style));
    }

    /// `units` more are done; `message` is the latest news.
    pub fn advance(&mut self, units: u64, message: &str) {
        if let Some(bar) = &self.bar {
            bar.set_message(message.to_string());
            bar.inc(units);
        }
    }

    /// The task ended.
    pub fn finish(&mut self) {
        if let Some(bar) = self.bar.take() {
            bar.finish_and_clear();
        }
    }

    /// A line above the bar.
    pub fn note(&mut self, message: &str) {
        match &self.bar {
            Some(bar) => bar.suspend(|| eprintln!("{message}")),
            None => eprintln!("{message}"),
        }
    }
}

/// The libraries report through the same bar.
impl Progress for Bar {
    fn start(&mut self, what: &str, total: u64) {
        Bar::start(self, what, total)
    }

    fn advance(&mut self, units: u64, message: &str) {
        Bar::advance(self, units, message)
    }

    fn finish(&mut self) {
        Bar::finish(self)
    }

    fn note(&mut self, message: &str) {
        Bar::note(self, message)
    }
}
