//! The library's integration tests, one module per subject, in one test binary:
//! the whole stack (burn, and wgpu where compiled in) is linked once, not once per file.

mod checkpoint;
mod parity_infer;
mod parsers;
