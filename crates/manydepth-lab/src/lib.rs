//! The research harness of manydepth-rs, apart from what a user runs: [`synth`] renders
//! driving sequences with exact depth, poses and moving-object masks in the KITTI raw layout,
//! and [`experiment`] trains ManyDepth (and its controls) on them from several seeds and scores
//! every run against the ground truth and reference lines.

pub mod experiment;
pub mod synth;
