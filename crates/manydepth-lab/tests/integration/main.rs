//! The lab program's end-to-end tests, in one test binary.

mod bad_input;
mod experiment;
mod synth;
