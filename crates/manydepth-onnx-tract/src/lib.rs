//! Nothing to link: the crate's test (`tests/tract.rs`, `cargo test -p manydepth-onnx-tract`)
//! runs the graphs that `manydepth::onnx` exports in tract and compares them with the model.
