//! The trainer's integration tests, one module per subject, in one test binary:
//! the whole stack (burn, and wgpu where compiled in) is linked once, not once per file.

mod controls;
mod data_parallel;
mod devices;
mod parity_train;
mod parsers;
mod synthetic;
