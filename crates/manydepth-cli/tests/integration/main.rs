//! The program's end-to-end tests, one module per subject, in one test binary:
//! the whole stack (burn, and wgpu where compiled in) is linked once, not once per file.

mod bad_input;
mod bad_runs;
mod cli_infer;
mod common;
mod eval;
mod nothing_destroyed;
mod stream_video;
mod train_smoke;
mod weights;
