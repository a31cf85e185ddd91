//! Self-supervised training of ManyDepth from monocular video, the standard benchmarks, and
//! test-time refinement.
//!
//! Data flows one way: [`data`] reads frames into [`data::batch::Batch`]es, [`step`] runs the
//! networks and [`loss`]es on them, [`optim`] is the optimiser, and [`trainer`] drives it, the
//! schedule, the logs and the checkpoints. [`eval`] scores trained models. Long work reports
//! through [`Progress`] rather than drawing anything itself.
#![warn(missing_docs)]

pub mod data;
pub mod error;
pub mod eval;
pub mod loss;
pub mod optim;
pub mod progress;
pub mod step;
pub mod trainer;
pub mod transform;

pub use error::{Error, Result};
pub use progress::{Progress, Silent};
pub use step::{StepConfig, TrainModels};
pub use trainer::options::TrainOptions;
pub use trainer::{run_train, TrainSummary, Trainer};
