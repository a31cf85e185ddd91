//! Ctrl-C, SIGTERM (as schedulers send) and SIGHUP, handled the same way by every command: a
//! command that can stop cleanly (training) asks for a flag that the first signal sets and
//! stops at its next safe point; any other command, and a second signal, removes what the
//! process staged and not yet committed (outputs under temporary names, scratch folders) and
//! exits with status 130, so that an interrupted command leaves nothing behind.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// The flag of the command that stops cleanly, where one asked for it.
static GRACEFUL: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// Installs the handler (once, before any work). A failure to install it is reported, not
/// fatal: the command then runs with the default handling.
pub fn install() {
    let result = ctrlc::set_handler(|| {
        if let Some(flag) = GRACEFUL.get() {
            if !flag.swap(true, Ordering::SeqCst) {
                eprintln!(
                    "\ninterrupted: stopping after this step and saving a checkpoint (again to \
                     quit at once)"
                );
                return;
            }
        }
        manydepth_io::output::remove_staged();
        std::process::exit(130);
    });
    if let Err(e) = result {
        eprintln!("warning: no interrupt handler ({e}): an interrupt leaves temporary files");
    }
}

/// A flag the next signal sets instead of ending the process (the first caller's).
pub fn stop_flag() -> Arc<AtomicBool> {
    GRACEFUL
        .get_or_init(|| Arc::new(AtomicBool::new(false)))
        .clone()
}
