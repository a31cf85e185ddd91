//! One ManyDepth training step: poses, the teacher and its loss, the student with its cost
//! volume and consistency loss, and the adaptive depth-bin update. No global state: the same
//! function can be wrapped by a multi-device or data-parallel strategy.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Gradients, Tensor};
use manydepth::checkpoint::{official_name, Network};
use manydepth::geometry::DepthRange;
use manydepth::model::{
    depth_bins, DepthDecoder, MatchingIntrinsics, MatchingOutput, MonoDepth, PoseNet,
    ResnetEncoderMatching,
};
use manydepth::paths::{self, PathVisitor};
use manydepth::{ManyDepth, ModelConfig, ModelParts};

use crate::data::batch::Batch;

mod config;
mod losses;
mod poses;

use crate::loss::matching_mask;
pub use config::{ConsistencyQuantity, PoseSource, StepConfig, Supervision};
use losses::Masking;
pub use losses::{Losses, ScaleLosses};

/// The networks being trained: the student (matching encoder and depth decoder), the pose
/// network and the single-frame teacher.
#[derive(burn::module::Module, Debug)]
pub struct TrainModels {
    /// The student's matching encoder.
    pub encoder: ResnetEncoderMatching,
    /// The student's depth decoder.
    pub depth: DepthDecoder,
    /// The pose network.
    pub pose: PoseNet,
    /// The teacher.
    pub mono: MonoDepth,
}

impl TrainModels {
    /// Freshly initialised networks of a model configuration.
    pub fn new(config: ModelConfig, device: &Device) -> Self {
        Self::from_model(ManyDepth::new(config, true, device)).expect("built with its teacher")
    }

    /// The networks of a loaded model, which must have its teacher.
    pub fn from_model(model: ManyDepth) -> Option<Self> {
        let parts = model.into_parts();
        Some(TrainModels {
            encoder: parts.encoder,
            depth: parts.depth,
            pose: parts.pose?,
            mono: parts.mono?,
        })
    }

    /// The networks with the teacher's and the pose network's parameters fixed, for the steps
    /// after the freeze: their passes record no graph. (The frozen step detaches their
    /// outputs, but a recorded graph that no backward pass consumes keeps its activations: the
    /// memory grew by about 130 MB a step at 192x64 until the run was killed.)
    pub fn freeze_teacher_and_pose(self) -> Self {
        TrainModels {
            pose: self.pose.set_require_grad(false),
            mono: self.mono.set_require_grad(false),
            ..self
        }
    }

    /// The networks as the model `infer` and `eval` use (no autodiff), with the cost volume's
    /// learned range in `config` (which must be the one the networks were built with) and the
    /// step's `pose_translation_scale` folded into the pose decoder.
    pub fn to_model(
        &self,
        config: ModelConfig,
        pose_translation_scale: f64,
    ) -> manydepth::Result<ManyDepth> {
        let encoder = self.encoder.valid();
        let device = encoder.devices().into_iter().next().unwrap_or_default();
        ManyDepth::from_parts(ModelParts {
            config,
            encoder,
            depth: self.depth.valid(),
            pose: Some(
                self.pose
                    .valid()
                    .with_translation_scaled(pose_translation_scale),
            ),
            mono: Some(self.mono.valid()),
            device,
        })
    }
}

/// Per-sample matching augmentation (p = 0.25 each in training).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchingAugmentation {
    /// The sample as it is.
    None,
    /// The lookup frames are replaced by the plain current frame; the estimated pose is kept.
    StaticCamera,
    /// All poses zero: no cost volume.
    ZeroCostVolume,
}

/// What a step produced.
pub struct StepOutputs {
    /// The losses' values (the student's and, while it trains, the teacher's summed), without
    /// gradients: [`TrainModels::backward`] differentiates `total`.
    pub losses: Losses,
    /// The student's part of `losses.total`, differentiable (none when a control trains the
    /// teacher alone).
    student_objective: Option<Tensor<1>>,
    /// While the teacher trains, its part (its loss and, through it, the pose network's),
    /// differentiable. The student sees the teacher's depth and the poses only detached, so the
    /// two parts are separate autodiff graphs.
    teacher_objective: Option<Tensor<1>>,
    /// While the teacher trains: the batch means of its per-image nearest and farthest depth,
    /// `[2]`, which [`update_trackers`] moves the cost volume's range towards.
    pub bin_targets: Option<Tensor<1>>,
    /// Teacher disparities, 4 scales, `[batch, 1, h, w]` each.
    pub mono_disp: [Tensor<4>; 4],
    /// The student's side of the step (none when a control trains the teacher alone).
    pub student: Option<StudentOutputs>,
}

/// The student's outputs of a step, and the poses it was given.
pub struct StudentOutputs {
    /// Student disparities, 4 scales, `[batch, 1, h, w]` each.
    pub disp: [Tensor<4>; 4],
    /// The loss's poses by source frame, `[batch, 4, 4]`.
    pub cam_t_cam: BTreeMap<i32, Tensor<3>>,
    /// The no-gradient poses the cost volume used, `[batch, 4, 4]`, by lookup frame.
    pub relative_poses: BTreeMap<i32, Tensor<3>>,
    /// The cost volume's lowest-cost disparity at full resolution, `[batch, height, width]`.
    pub lowest_cost: Tensor<3>,
    /// Where the student's reprojection loss applies, `[batch, height, width]`.
    pub consistency_mask: Tensor<3>,
}

/// What a step needs besides the batch.
pub struct StepContext<'a> {
    /// The loss options.
    pub config: &'a StepConfig,
    /// The cost volume's current range.
    pub trackers: DepthRange,
    /// False once the teacher and pose networks are frozen; their networks should then be
    /// [`TrainModels::freeze_teacher_and_pose`]'s, or every step keeps their recorded passes.
    pub train_teacher_and_pose: bool,
    /// One per sample.
    pub augmentation: &'a [MatchingAugmentation],
    /// One per sample: the seed of its automasking tie-break noise.
    pub noise_seeds: &'a [u64],
}

impl TrainModels {
    /// Runs the step's forward passes and losses; [`TrainModels::backward`] then gives the
    /// gradients for the optimiser.
    ///
    /// After the freeze the teacher and pose network still run as the published trainer runs
    /// them (in training mode under `no_grad`): BatchNorm on batch statistics, its running
    /// statistics updated, no gradient reaching their weights.
    pub fn step(&self, batch: &Batch, ctx: &StepContext) -> StepOutputs {
        let opts = ctx.config;
        match opts.supervision {
            Supervision::Photometric => {}
            Supervision::GroundTruthDepth => return self.depth_supervised(batch, ctx),
            Supervision::PoseByTrueDepth { depth_scale } => {
                return self.pose_by_true_depth(batch, ctx, depth_scale)
            }
        }
        // The teacher's forward pass shares nothing with the pose network's and the student's,
        // so the two run side by side (each op is parallel too, but many are too small to fill
        // the cores). The backward pass does not depend on this: burn orders it by the graph.
        // The pose network's three passes stay in one order: each updates its BatchNorm
        // running statistics.
        let (mono_disp, (cam_t_cam, relative_poses, (matching, augmentation), disp)) = rayon::join(
            || {
                let disp = self.mono.forward(batch.frames[&0].color_aug.clone());
                if ctx.train_teacher_and_pose {
                    disp
                } else {
                    disp.map(|d| d.detach())
                }
            },
            || {
                let cam_t_cam = self.loss_poses(batch, ctx);
                let relative_poses = self.matching_poses(batch, opts);
                let (matching, augmentation) = self.student(batch, ctx, &relative_poses);
                let disp = self.depth.forward(&matching.features);
                (cam_t_cam, relative_poses, (matching, augmentation), disp)
            },
        );
        let (mono, student) = rayon::join(
            || self.reconstruct(batch, &mono_disp, &cam_t_cam, false, opts),
            || self.reconstruct(batch, &disp, &cam_t_cam, true, opts),
        );

        let (lowest_cost, consistency_mask) =
            consistency(batch, &matching, &mono.depth[0], opts.motion_masking);
        // The teacher's losses only count while it trains.
        let (mono_losses, student_losses) = rayon::join(
            || {
                ctx.train_teacher_and_pose.then(|| {
                    let teacher = Masking::Teacher {
                        noise_seeds: ctx.noise_seeds,
                    };
                    self.losses(batch, &mono_disp, &mono, teacher, opts)
                })
            },
            || {
                let masking = Masking::Student {
                    consistency_mask: consistency_mask.clone(),
                    augmentation,
                    mono_depth: &mono.depth,
                };
                self.losses(batch, &disp, &student, masking, opts)
            },
        );

        let (losses, teacher_objective) = match mono_losses {
            Some(mono_losses) => (student_losses.plus(&mono_losses), Some(mono_losses.total)),
            None => (student_losses.detached(), None),
        };
        let bin_targets = ctx
            .train_teacher_and_pose
            .then(|| depth_extremes(&mono.depth[0]));
        StepOutputs {
            losses,
            student_objective: Some(student_losses.total),
            teacher_objective,
            bin_targets,
            mono_disp,
            student: Some(StudentOutputs {
                disp,
                cam_t_cam,
                relative_poses,
                lowest_cost: lowest_cost.squeeze_dim::<3>(1),
                consistency_mask: consistency_mask.squeeze_dim::<3>(1),
            }),
        }
    }

    /// The gradients of `factor` times the step's `losses.total`, for every network.
    ///
    /// The student's and the teacher's parts are separate graphs and are differentiated side by
    /// side (one backward pass holds its graph for its whole length); the teacher's and the
    /// pose network's gradients are then moved into the student's container.
    pub fn backward(&self, out: &StepOutputs, factor: f64) -> Gradients {
        let grads = |objective: &Tensor<1>| objective.clone().mul_scalar(factor).backward();
        let (student, teacher) = match (&out.student_objective, &out.teacher_objective) {
            (Some(student), Some(teacher)) => (student, teacher),
            (Some(one), None) | (None, Some(one)) => return grads(one),
            (None, None) => unreachable!("a step trains the student, the teacher or both"),
        };
        let (mut all, mut teacher) = rayon::join(|| grads(student), || grads(teacher));
        let mut mover = MoveGrads {
            from: &mut teacher,
            to: &mut all,
        };
        self.mono.visit(&mut mover);
        self.pose.visit(&mut mover);
        all
    }

    /// The student's matching encoder on the augmented lookup frames, and the mask of
    /// augmented samples (see [`augmented_lookup`]).
    fn student(
        &self,
        batch: &Batch,
        ctx: &StepContext,
        relative_poses: &BTreeMap<i32, Tensor<3>>,
    ) -> (MatchingOutput, Tensor<4>) {
        let opts = ctx.config;
        let (images, poses, augmentation) = augmented_lookup(batch, ctx, relative_poses);
        let bins = depth_bins(ctx.trackers, opts.num_depth_bins, opts.binning);
        let intrinsics = MatchingIntrinsics {
            k: batch.k[2].clone(),
            inv_k: batch.inv_k[2].clone(),
        };
        // The current frame first, as published: each pass updates BatchNorm's running
        // statistics, which depend on the order.
        let (f0, f1) = self.encoder.extract(batch.frames[&0].color_aug.clone());
        let lookup = self.encoder.lookup(images, poses);
        let matching = self
            .encoder
            .match_and_encode(f0, f1, Some(lookup), &intrinsics, &bins);
        (matching, augmentation)
    }
}

/// The student's lookup images `[batch, frames, 3, h, w]` and poses `[batch, frames, 4, 4]`
/// after the per-sample matching augmentation (static camera: the plain current frame instead,
/// the estimated pose kept; zero cost volume: all poses zero), and the mask `[batch, 1, 1, 1]`
/// of augmented samples.
fn augmented_lookup(
    batch: &Batch,
    ctx: &StepContext,
    relative_poses: &BTreeMap<i32, Tensor<3>>,
) -> (Tensor<5>, Tensor<4>, Tensor<4>) {
    let current = batch.frames[&0].color[0].clone();
    let device = current.device();
    let [b, _, _, _] = current.dims();
    let flags = |which: MatchingAugmentation| {
        let v: Vec<f32> = ctx
            .augmentation
            .iter()
            .map(|&a| if a == which { 1.0 } else { 0.0 })
            .collect();
        Tensor::<1>::from_floats(v.as_slice(), &device)
    };
    let (static_cam, zero_cv) = (
        flags(MatchingAugmentation::StaticCamera),
        flags(MatchingAugmentation::ZeroCostVolume),
    );
    let ids = &ctx.config.lookup_ids;
    let images = Tensor::stack::<5>(
        ids.iter()
            .map(|f| batch.frames[f].color_aug.clone())
            .collect(),
        1,
    );
    let s5 = static_cam.clone().reshape([b, 1, 1, 1, 1]);
    let images = images * s5.clone().neg().add_scalar(1.0)
        + current.unsqueeze_dim::<5>(1).repeat_dim(1, ids.len()) * s5;
    let poses = Tensor::stack::<4>(ids.iter().map(|f| relative_poses[f].clone()).collect(), 1);
    let poses = poses * zero_cv.clone().reshape([b, 1, 1, 1]).neg().add_scalar(1.0);
    let augmentation = (static_cam + zero_cv).reshape([b, 1, 1, 1]);
    (images, poses, augmentation)
}

/// The batch means of the per-image minimum and maximum depth, `[2]`.
fn depth_extremes(depth: &Tensor<4>) -> Tensor<1> {
    let d = depth.clone().detach();
    let [b, _, _, _] = d.dims();
    let flat = d.reshape([b as i32, -1]);
    Tensor::cat(
        vec![
            flat.clone().min_dim(1).mean().reshape([1]),
            flat.max_dim(1).mean().reshape([1]),
        ],
        0,
    )
}

/// The published adaptive bins: the EMA (momentum 0.99) of the teacher's batch-mean per-image
/// minimum (x0.9, floored at the output range's minimum) and maximum (x1.1) depth, `extremes`
/// as [`StepOutputs::bin_targets`] holds them.
pub fn update_trackers(trackers: DepthRange, extremes: [f64; 2]) -> DepthRange {
    let lo = (extremes[0] * 0.9).max(DepthRange::OUTPUT.min);
    let hi = extremes[1] * 1.1;
    DepthRange {
        min: trackers.min * 0.99 + lo * 0.01,
        max: trackers.max * 0.99 + hi * 0.01,
    }
}

/// Moves the gradients of a module's parameters from one container into another.
struct MoveGrads<'a> {
    from: &'a mut Gradients,
    to: &'a mut Gradients,
}

impl ModuleVisitor for MoveGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        if let Some(grad) = value.grad_remove(self.from) {
            value.grad_replace(self.to, grad);
        }
    }
}

/// The cost volume's lowest-cost map and its consistency mask at the loss resolution: the
/// confidence mask, and with motion masking only where the lowest cost agrees with the
/// teacher's depth.
fn consistency(
    batch: &Batch,
    matching: &MatchingOutput,
    mono_depth: &Tensor<4>,
    motion_masking: bool,
) -> (Tensor<4>, Tensor<4>) {
    let [_, _, h, w] = batch.frames[&0].color[0].dims();
    let nearest = |t: Tensor<3>| {
        interpolate(
            t.unsqueeze_dim::<4>(1),
            InterpolateOptions::new(InterpolateMode::Nearest)
                .with_align_corners(false)
                .with_output_size([h, w]),
        )
    };
    let lowest_cost = nearest(matching.lowest_cost.clone());
    let mut mask = nearest(matching.confidence.clone());
    if motion_masking {
        // Detached: a mask has no gradient, and an op on both networks' tensors would join
        // their graphs (see `TrainModels::backward`).
        mask = mask * matching_mask(mono_depth.clone().detach(), lowest_cost.clone());
    }
    (lowest_cost, mask)
}

/// Collects the L2 norm of each parameter's gradient under its official name.
struct GradNorms<'a> {
    grads: &'a Gradients,
    net: Network,
    out: BTreeMap<String, f64>,
}

impl PathVisitor for GradNorms<'_> {
    fn float<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        if let Some(grad) = param.val().grad(self.grads) {
            let norm: f32 = grad.powi_scalar(2).sum().sqrt().into_scalar();
            let name = format!("{}.{}", self.net.stem(), official_name(path, self.net));
            self.out.insert(name, norm as f64);
        }
    }
}

/// The gradient norm of every trained parameter, keyed `network.official.key` (e.g.
/// `mono_encoder.encoder.conv1.weight`), as the published trainer's parameters are named.
pub fn grad_norms(models: &TrainModels, grads: &Gradients) -> BTreeMap<String, f64> {
    let norms = |net| GradNorms {
        grads,
        net,
        out: BTreeMap::new(),
    };
    [
        paths::visit(&models.encoder, norms(Network::Encoder)).out,
        paths::visit(&models.depth, norms(Network::Depth)).out,
        paths::visit(&models.pose.encoder, norms(Network::PoseEncoder)).out,
        paths::visit(&models.pose.decoder, norms(Network::Pose)).out,
        paths::visit(&models.mono.encoder, norms(Network::MonoEncoder)).out,
        paths::visit(&models.mono.decoder, norms(Network::MonoDepth)).out,
    ]
    .into_iter()
    .flatten()
    .collect()
}
