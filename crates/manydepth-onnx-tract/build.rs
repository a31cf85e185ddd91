include!("../manydepth-testkit/shared_data.rs");
