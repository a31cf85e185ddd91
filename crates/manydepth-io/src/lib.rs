//! What the manydepth crates need of the file system, kept in one place: the rule every output
//! of every command follows ([`output`]), writes that land whole or not at all
//! ([`output::Transaction`], [`output::atomic_write`]), the frames of a sequence on disk
//! ([`frames`], feature `frames`), colour maps ([`colour`], feature `colour`), and the memory
//! and disk a piece of work may use ([`resources`]).

#[cfg(feature = "colour")]
pub mod colour;
mod error;
#[cfg(feature = "frames")]
pub mod frames;
pub mod output;
pub mod resources;

pub use error::{Error, Result};
