//! Copies of the networks on the devices after the first, for data-parallel steps.
//!
//! burn's `fork` shares a module's BatchNorm running statistics between the copies (and moves
//! them to the copy's device), so each device keeps its own networks here, built once, and
//! receives the first device's parameters and statistics before every step, under the first
//! device's parameter ids so that their gradients add up with burn's accumulator. As in
//! PyTorch's DDP (which broadcasts the first rank's buffers), the statistics the run keeps are
//! those of the first device's part of the batch.

use std::collections::HashMap;

use burn::module::{Flag, Module, Param, ParamId};
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Tensor};
use manydepth::paths::{self, PathMapper, PathVisitor};

use crate::data::batch::Batch;
use crate::step::{StepContext, TrainModels};
use manydepth::to_vec;

/// A float tensor of the source, flattened, with its shape and parameter id.
struct Stored {
    id: ParamId,
    dims: Vec<usize>,
    values: Tensor<1>,
}

/// Collects every float tensor (parameters and running statistics) and training flag by module
/// path.
#[derive(Default)]
struct Collect {
    tensors: HashMap<String, Stored>,
    flags: HashMap<String, bool>,
}

impl PathVisitor for Collect {
    fn float<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        let tensor = param.val();
        let dims = tensor.dims().to_vec();
        let n = dims.iter().product::<usize>();
        self.tensors.insert(
            path.to_string(),
            Stored {
                id: param.id,
                dims,
                values: tensor.without_autodiff().reshape([n]),
            },
        );
    }

    fn flag(&mut self, path: &str, flag: &Param<Flag>) {
        self.flags.insert(path.to_string(), flag.val().is_enabled());
    }
}

/// Replaces every float tensor of the target by the source's at the same path.
struct Assign<'a> {
    source: &'a Collect,
    device: &'a Device,
}

impl PathMapper for Assign<'_> {
    fn float<const D: usize>(&mut self, path: &str, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let stored = &self.source.tensors[path];
        let dims: [usize; D] = std::array::from_fn(|i| stored.dims[i]);
        let plain = self.device.clone().without_autodiff();
        let tensor = stored.values.clone().reshape(dims).to_device(&plain);
        // A fresh leaf on the replica's autodiff device, tracked where the replica's was.
        let mut tensor = tensor.autodiff();
        if param.val().is_require_grad() {
            tensor = tensor.require_grad();
        }
        Param::initialized(stored.id, tensor)
    }

    fn flag(&mut self, path: &str, flag: Param<Flag>) -> Param<Flag> {
        let enabled = self.source.flags[path];
        flag.with_value(enabled)
    }
}

/// The networks on each device after the first.
pub struct Replicas {
    models: Vec<(TrainModels, Device)>,
}

impl Replicas {
    /// Networks made by `make` on each of `devices` (their values come with
    /// [`Replicas::sync`]).
    pub fn new(make: impl Fn(&Device) -> TrainModels, devices: &[Device]) -> Self {
        Replicas {
            models: devices.iter().map(|d| (make(d), d.clone())).collect(),
        }
    }

    /// Copies the first device's networks into every replica, which then returns them.
    pub fn sync(&mut self, main: &TrainModels) -> Vec<&TrainModels> {
        let collect = paths::visit(main, Collect::default());
        for (replica, device) in &mut self.models {
            let assign = Assign {
                source: &collect,
                device,
            };
            *replica = paths::map(replica.clone(), assign);
        }
        self.models.iter().map(|(m, _)| m).collect()
    }
}

/// What a data-parallel step produced.
pub struct DataParallelOutput {
    /// The gradient of the batch's loss (the mean of the parts' losses), on the first device.
    pub grads: GradientsParams,
    /// That loss.
    pub loss: f64,
    /// The mean of the parts' [`crate::step::StepOutputs::bin_targets`], where they have them
    /// (while the teacher trains photometrically).
    pub bin_targets: Option<[f64; 2]>,
    /// The mean of the parts' loss terms under their published names, when asked for.
    pub scalars: Option<Vec<(String, f64)>>,
}

/// One forward and backward pass of each part of a batch on its copy of the networks (the
/// first copy, whose BatchNorm updates are the ones the run keeps, on this thread; the others
/// beside it), with the gradients of the mean of the parts' losses summed on the first copy's
/// device by burn's accumulator.
pub fn data_parallel_step(
    copies: &[&TrainModels],
    shards: Vec<Batch>,
    contexts: &[StepContext],
    read_scalars: bool,
) -> DataParallelOutput {
    let scale = 1.0 / copies.len() as f64;
    let main = copies[0];
    let main_device = main.devices().into_iter().next().unwrap_or_default();
    let run = |batch: Batch, models: &TrainModels, ctx: &StepContext| {
        let out = models.step(&batch, ctx);
        let mut read = vec![out.losses.total.clone()];
        read.extend(out.bin_targets.clone());
        let values: Vec<f64> = to_vec(Tensor::cat(read, 0))
            .into_iter()
            .map(f64::from)
            .collect();
        let scalars = read_scalars.then(|| out.losses.scalars());
        let grads = models.backward(&out, scale);
        let grads = GradientsParams::from_grads(grads, models).to_device(&main_device, models);
        (grads, values, scalars)
    };
    let mut parts = shards.into_iter().zip(copies.iter().zip(contexts));
    let (first, (first_models, first_ctx)) = parts.next().expect("one part per copy");
    let results: Vec<_> = std::thread::scope(|s| {
        let others: Vec<_> = parts
            .map(|(batch, (models, ctx))| s.spawn(move || run(batch, models, ctx)))
            .collect();
        let mut results = vec![run(first, first_models, first_ctx)];
        results.extend(
            others
                .into_iter()
                .map(|h| h.join().expect("a device's step panicked")),
        );
        results
    });
    // Only steps that move the cost volume's range report its targets (the photometric step
    // while the teacher trains; not the controls).
    let has_targets = results.iter().all(|(_, values, _)| values.len() == 3);
    let mut accumulator = GradientsAccumulator::new();
    let mut sums = [0.0; 3];
    let mut scalars: Option<Vec<(String, f64)>> = None;
    for (grads, values, part_scalars) in results {
        accumulator.accumulate(main, grads);
        for (s, v) in sums.iter_mut().zip(&values) {
            *s += v * scale;
        }
        if let Some(part) = part_scalars {
            let merged =
                scalars.get_or_insert_with(|| part.iter().map(|(k, _)| (k.clone(), 0.0)).collect());
            for ((_, m), (_, v)) in merged.iter_mut().zip(part) {
                *m += v * scale;
            }
        }
    }
    DataParallelOutput {
        grads: accumulator.grads(),
        loss: sums[0],
        bin_targets: has_targets.then_some([sums[1], sums[2]]),
        scalars,
    }
}
