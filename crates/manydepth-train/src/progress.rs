//! How long work reports its progress: the library counts, the program draws (bars, logs).

/// Receives the progress of one long task at a time (an epoch, an evaluation, an export).
pub trait Progress {
    /// A task of `total` units (examples, frames) begins; `what` names it.
    fn start(&mut self, what: &str, total: u64) {
        let _ = (what, total);
    }

    /// `units` more are done; `message` is the latest news (e.g. the loss).
    fn advance(&mut self, units: u64, message: &str) {
        let _ = (units, message);
    }

    /// The task ended.
    fn finish(&mut self) {}

    /// Something the user should know that is not an error (a choice made, data left out).
    fn note(&mut self, message: &str) {
        let _ = message;
    }
}

/// Reports nothing.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl Progress for Silent {}
