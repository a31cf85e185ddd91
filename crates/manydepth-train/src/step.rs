//! One ManyDepth training step: poses, the teacher and its loss, the student with its cost
//! volume and consistency loss, and the adaptive depth-bin update. No global state: the same
//! function can be wrapped by a multi-device or data-parallel strategy.

use std::collections::BTreeMap;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Gradients, Tensor, TensorData};
use manydepth::checkpoint::{
    official_name, NetworkFile, DEPTH, ENCODER, MONO_DEPTH, MONO_ENCODER, POSE, POSE_ENCODER,
};
use manydepth::geometry::{backproject, chain_poses, grid_sample_border, project, DepthRange};
use manydepth::image::resize_bilinear;
use manydepth::model::depth_decoder::DepthDecoder;
use manydepth::model::matching_encoder::{
    depth_bins, DepthBinning, MatchingIntrinsics, MatchingOutput, ResnetEncoderMatching,
};
use manydepth::model::{pose_matrix, MonoDepth, PoseNet};
use manydepth::paths::{self, PathVisitor};
use manydepth::{ManyDepth, ModelConfig, ModelParts};

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use crate::data::batch::{Batch, SCALES};
use crate::error::{Error, Result};
use crate::loss::{
    automask, combine_sources, matching_mask, mean_normalised, reprojection_loss, smooth_loss,
};
use manydepth::viz::to_vec;

/// What one step computes and how: the published trainer's loss options.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StepConfig {
    /// Loss scales, each in 0..4 (the published 0, 1, 2, 3).
    pub scales: Vec<usize>,
    /// Frames the loss reconstructs the current one from, after 0 (the published -1, 1).
    pub source_ids: Vec<i32>,
    /// Previous (negative) and, with the future frame, next frames in the cost volume.
    pub lookup_ids: Vec<i32>,
    /// The range the sigmoid disparity maps to for the losses.
    pub depth: DepthRange,
    /// Cost-volume planes.
    pub num_depth_bins: usize,
    /// How they are spaced.
    pub binning: DepthBinning,
    /// Weight of the edge-aware smoothness at scale 0 (halved per scale).
    pub disparity_smoothness: f64,
    /// Losses at each scale's own resolution (Monodepth v1) instead of upsampled.
    pub v1_multiscale: bool,
    /// Average the reprojection over sources instead of the minimum.
    pub avg_reprojection: bool,
    /// The teacher's automasking of static pixels.
    pub automasking: bool,
    /// SSIM in the photometric error (else L1 alone).
    pub ssim: bool,
    /// The consistency mask that distrusts the cost volume where the teacher disagrees.
    pub motion_masking: bool,
    /// Mask out augmented samples from the student's reprojection loss.
    pub matching_augmentation: bool,
}

impl Default for StepConfig {
    /// The published defaults.
    fn default() -> Self {
        StepConfig {
            scales: vec![0, 1, 2, 3],
            source_ids: vec![-1, 1],
            lookup_ids: vec![-1],
            depth: DepthRange::OUTPUT,
            num_depth_bins: 96,
            binning: DepthBinning::Linear,
            disparity_smoothness: 1e-3,
            v1_multiscale: false,
            avg_reprojection: false,
            automasking: true,
            ssim: true,
            motion_masking: true,
            matching_augmentation: true,
        }
    }
}

impl StepConfig {
    /// Every frame a sample needs, current first: the loss sources, then lookup frames not
    /// among them.
    pub fn frame_ids(&self) -> Vec<i32> {
        let mut ids = vec![0];
        for &id in self.source_ids.iter().chain(&self.lookup_ids) {
            if !ids.contains(&id) {
                ids.push(id);
            }
        }
        ids
    }

    /// Checks what the step's indexing relies on, naming the field and the rule.
    pub fn validate(&self) -> Result<()> {
        if self.scales.is_empty() || self.scales.iter().any(|&s| s >= SCALES) {
            return Err(Error::option(
                "step.scales",
                format!(
                    "each scale must be in 0..{SCALES}, and one at least (got {:?})",
                    self.scales
                ),
            ));
        }
        let mut seen = std::collections::BTreeSet::new();
        if let Some(dup) = self.scales.iter().find(|s| !seen.insert(**s)) {
            return Err(Error::option("step.scales", format!("{dup} appears twice")));
        }
        let mut seen = std::collections::BTreeSet::new();
        if self.source_ids.is_empty()
            || self.source_ids.contains(&0)
            || !self.source_ids.iter().all(|f| seen.insert(*f))
        {
            return Err(Error::option(
                "step.source_ids",
                format!(
                    "the frames the current one is reconstructed from: at least one, none of \
                     them 0 (the current frame), each once (got {:?})",
                    self.source_ids
                ),
            ));
        }
        if self.lookup_ids.is_empty() || self.lookup_ids.contains(&0) {
            return Err(Error::option(
                "step.lookup_ids",
                "at least one lookup frame, not the current one",
            ));
        }
        self.depth
            .check()
            .map_err(|problem| Error::option("step.depth", problem))?;
        if self.num_depth_bins == 0 {
            return Err(Error::option("step.num_depth_bins", "must be at least 1"));
        }
        if !(self.disparity_smoothness.is_finite() && self.disparity_smoothness >= 0.0) {
            return Err(Error::option(
                "step.disparity_smoothness",
                "must be finite and not negative",
            ));
        }
        Ok(())
    }
}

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

    /// The networks as the model `infer` and `eval` use (no autodiff), with the cost volume's
    /// learned range in `config`.
    pub fn to_model(&self, config: ModelConfig) -> ManyDepth {
        let encoder = self.encoder.valid();
        let device = encoder.devices().into_iter().next().unwrap_or_default();
        ManyDepth::from_parts(ModelParts {
            config,
            encoder,
            depth: self.depth.valid(),
            pose: Some(self.pose.valid()),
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

/// Loss terms of one scale, teacher and student summed as the published trainer logs them.
#[derive(Debug, Clone)]
pub struct ScaleLosses {
    /// The masked photometric reprojection loss.
    pub reprojection: Tensor<1>,
    /// The student's consistency loss.
    pub consistency: Tensor<1>,
    /// Their sum with the scale's smoothness term.
    pub loss: Tensor<1>,
}

/// A step's losses, per scale and averaged over the scales.
#[derive(Debug, Clone)]
pub struct Losses {
    /// One entry per loss scale.
    pub scales: Vec<ScaleLosses>,
    /// What is differentiated, `[1]`.
    pub total: Tensor<1>,
}

/// What a step produced.
pub struct StepOutputs {
    /// The losses' values (the student's and, while it trains, the teacher's summed), without
    /// gradients: [`TrainModels::backward`] differentiates `total`.
    pub losses: Losses,
    /// The student's part of `losses.total`, differentiable.
    student_objective: Tensor<1>,
    /// While the teacher trains, its part (its loss and, through it, the pose network's),
    /// differentiable. The student sees the teacher's depth and the poses only detached, so the
    /// two parts are separate autodiff graphs.
    teacher_objective: Option<Tensor<1>>,
    /// While the teacher trains: the batch means of its per-image nearest and farthest depth,
    /// `[2]`, which [`update_trackers`] moves the cost volume's range towards.
    pub bin_targets: Option<Tensor<1>>,
    /// Student disparities, 4 scales, `[batch, 1, h, w]` each.
    pub disp: [Tensor<4>; 4],
    /// Teacher disparities, likewise.
    pub mono_disp: [Tensor<4>; 4],
    /// The loss's poses by source frame, `[batch, 4, 4]`.
    pub cam_t_cam: BTreeMap<i32, Tensor<3>>,
    /// The no-gradient poses the cost volume used, `[batch, 4, 4]`, by lookup frame.
    pub relative_poses: BTreeMap<i32, Tensor<3>>,
    /// The cost volume's lowest-cost disparity at full resolution, `[batch, height, width]`.
    pub lowest_cost: Tensor<3>,
    /// Where the student's reprojection loss applies, `[batch, height, width]`.
    pub consistency_mask: Tensor<3>,
}

/// Per-scale depth and warped sources of one network's disparities.
struct Reconstruction {
    depth: Vec<Tensor<4>>,
    /// warped[scale][i] for the i-th loss source frame.
    warped: Vec<Vec<Tensor<4>>>,
}

/// How the losses of one network treat pixels.
#[allow(clippy::large_enum_variant)] // built once per loss call
enum Masking<'a> {
    /// The teacher: automasking against the unwarped sources (unless disabled), ties broken by
    /// noise from each sample's seed.
    Teacher { noise_seeds: &'a [u64] },
    /// The student: the reprojection where the cost volume is trusted and no augmentation was
    /// applied, the consistency loss to the teacher's depth elsewhere.
    Student {
        consistency_mask: Tensor<4>,
        augmentation: Tensor<4>,
        mono_depth: &'a [Tensor<4>],
    },
}

/// What a step needs besides the batch.
pub struct StepContext<'a> {
    /// The loss options.
    pub config: &'a StepConfig,
    /// The cost volume's current range.
    pub trackers: DepthRange,
    /// False once the teacher and pose networks are frozen.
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
        let mut consistency_mask = nearest(matching.confidence.clone());
        if opts.motion_masking {
            // Detached: a mask has no gradient, and an op on both networks' tensors would join
            // their graphs (see `TrainModels::backward`).
            let mono_depth = mono.depth[0].clone().detach();
            consistency_mask = consistency_mask * matching_mask(mono_depth, lowest_cost.clone());
        }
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
            student_objective: student_losses.total,
            teacher_objective,
            bin_targets,
            disp,
            mono_disp,
            cam_t_cam,
            relative_poses,
            lowest_cost: lowest_cost.squeeze_dim::<3>(1),
            consistency_mask: consistency_mask.squeeze_dim::<3>(1),
        }
    }

    /// The gradients of `factor` times the step's `losses.total`, for every network.
    ///
    /// The student's and the teacher's parts are separate graphs and are differentiated side by
    /// side (one backward pass holds its graph for its whole length); the teacher's and the
    /// pose network's gradients are then moved into the student's container.
    pub fn backward(&self, out: &StepOutputs, factor: f64) -> Gradients {
        let grads = |objective: &Tensor<1>| objective.clone().mul_scalar(factor).backward();
        let Some(teacher) = &out.teacher_objective else {
            return grads(&out.student_objective);
        };
        let (mut all, mut teacher) =
            rayon::join(|| grads(&out.student_objective), || grads(teacher));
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

    /// The poses of the loss's source frames, in temporal order: cat[I-1, I0] inverted,
    /// cat[I0, I1]; without gradients once the pose network is frozen.
    fn loss_poses(&self, batch: &Batch, ctx: &StepContext) -> BTreeMap<i32, Tensor<3>> {
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        ctx.config
            .source_ids
            .iter()
            .map(|&f| {
                let out = if f < 0 {
                    self.pose.forward(aug(f), aug(0))
                } else {
                    self.pose.forward(aug(0), aug(f))
                };
                let pose = pose_matrix(&out, f < 0);
                let pose = if ctx.train_teacher_and_pose {
                    pose
                } else {
                    pose.detach()
                };
                (f, pose)
            })
            .collect()
    }

    /// The poses the cost volume matches with, without gradients, chained 0 -> -1 -> -2; zero
    /// where the lookup image is black (a missing frame).
    fn matching_poses(&self, batch: &Batch, opts: &StepConfig) -> BTreeMap<i32, Tensor<3>> {
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        // The pose network runs in the order of `lookup_ids` (the future frame first): each
        // pass updates its BatchNorm running statistics.
        let mut poses: BTreeMap<i32, Tensor<3>> = opts
            .lookup_ids
            .iter()
            .filter(|&&f| f > 0)
            .map(|&f| {
                (
                    f,
                    pose_matrix(&self.pose.forward(aug(f - 1), aug(f)), false),
                )
            })
            .collect();
        let past: Vec<i32> = opts.lookup_ids.iter().copied().filter(|&f| f < 0).collect();
        // Each past frame's link maps the frame after it into it.
        let link = |f: i32| pose_matrix(&self.pose.forward(aug(f), aug(f + 1)), true);
        if let Some(&first) = past.first() {
            let chained = chain_poses(link(first), past[1..].iter().map(|&f| link(f)));
            poses.extend(past.iter().copied().zip(chained));
        }
        poses
            .into_iter()
            .map(|(f, pose)| {
                let present = aug(f)
                    .sum_dim(3)
                    .sum_dim(2)
                    .sum_dim(1)
                    .not_equal_elem(0.0)
                    .float(); // (B,1,1,1)
                let [b, _, _, _] = present.dims();
                (f, (pose * present.reshape([b, 1, 1])).detach())
            })
            .collect()
    }

    /// Depth at each scale and the sources warped into the current frame with it.
    fn reconstruct(
        &self,
        batch: &Batch,
        disp: &[Tensor<4>; 4],
        cam_t_cam: &BTreeMap<i32, Tensor<3>>,
        student: bool,
        opts: &StepConfig,
    ) -> Reconstruction {
        let [_, _, h, w] = batch.frames[&0].color[0].dims();
        let mut depth = vec![];
        let mut warped = vec![];
        for &scale in &opts.scales {
            let (d, source_scale) = if opts.v1_multiscale {
                (disp[scale].clone(), scale)
            } else {
                (resize_bilinear(disp[scale].clone(), h, w), 0)
            };
            let (_, d) = opts.depth.disp_to_depth(d);
            let [_, _, sh, sw] = d.dims();
            let points = backproject(d.clone(), batch.inv_k[source_scale].clone());
            let frames = opts
                .source_ids
                .iter()
                .map(|f| {
                    // The student's loss does not train the pose network.
                    let t = if student {
                        cam_t_cam[f].clone().detach()
                    } else {
                        cam_t_cam[f].clone()
                    };
                    let grid = project(points.clone(), batch.k[source_scale].clone(), t, sh, sw);
                    grid_sample_border(batch.frames[f].color[source_scale].clone(), grid)
                })
                .collect();
            depth.push(d);
            warped.push(frames);
        }
        Reconstruction { depth, warped }
    }

    fn losses(
        &self,
        batch: &Batch,
        disp: &[Tensor<4>; 4],
        rec: &Reconstruction,
        masking: Masking,
        opts: &StepConfig,
    ) -> Losses {
        let mut scales = vec![];
        let mut total: Option<Tensor<1>> = None;
        for (i, &scale) in opts.scales.iter().enumerate() {
            let source_scale = if opts.v1_multiscale { scale } else { 0 };
            let target = batch.frames[&0].color[source_scale].clone();
            let per_source = rec.warped[i]
                .iter()
                .map(|p| reprojection_loss(p.clone(), target.clone(), opts.ssim))
                .collect();
            let reprojection = combine_sources(per_source, opts.avg_reprojection);
            let device = target.device();
            let (mask, consistency) = match &masking {
                Masking::Teacher { noise_seeds } if opts.automasking => {
                    let identity = opts
                        .source_ids
                        .iter()
                        .map(|f| {
                            reprojection_loss(
                                batch.frames[f].color[source_scale].clone(),
                                target.clone(),
                                opts.ssim,
                            )
                        })
                        .collect();
                    let identity = combine_sources(identity, opts.avg_reprojection);
                    // Noise breaks ties between equal losses (e.g. black borders).
                    let noise = tie_break_noise(noise_seeds, scale, identity.dims(), &device);
                    (automask(reprojection.clone(), identity + noise), None)
                }
                Masking::Teacher { .. } => (reprojection.ones_like(), None),
                Masking::Student {
                    consistency_mask,
                    augmentation,
                    mono_depth,
                } => {
                    let mut mask = reprojection.ones_like();
                    if opts.motion_masking {
                        mask = mask * consistency_mask.clone();
                    }
                    if opts.matching_augmentation {
                        mask = mask * augmentation.clone().neg().add_scalar(1.0);
                    }
                    let elsewhere = mask.clone().neg().add_scalar(1.0);
                    let gap = (rec.depth[i].clone() - mono_depth[i].clone().detach()).abs();
                    (mask, Some((gap * elsewhere).mean()))
                }
            };
            let reproj = (reprojection * mask.clone()).sum() / mask.sum().add_scalar(1e-7);
            let consistency = consistency.unwrap_or_else(|| Tensor::zeros([1], &device));
            let smooth = smooth_loss(
                mean_normalised(disp[scale].clone()),
                batch.frames[&0].color[scale].clone(),
            );
            let loss = reproj.clone()
                + consistency.clone()
                + smooth.mul_scalar(opts.disparity_smoothness / (1 << scale) as f64);
            total = Some(match total {
                Some(t) => t + loss.clone(),
                None => loss.clone(),
            });
            scales.push(ScaleLosses {
                reprojection: reproj,
                consistency,
                loss,
            });
        }
        let total = total
            .expect("at least one scale")
            .div_scalar(opts.scales.len() as f64);
        Losses { scales, total }
    }
}

impl Losses {
    /// The terms under the published names (`loss`, `loss/0`, `reproj_loss/0`,
    /// `consistency_loss/0`, ...), read back in one transfer.
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut tensors = vec![("loss".to_string(), self.total.clone())];
        for (s, l) in self.scales.iter().enumerate() {
            tensors.push((format!("loss/{s}"), l.loss.clone()));
            tensors.push((format!("reproj_loss/{s}"), l.reprojection.clone()));
            tensors.push((format!("consistency_loss/{s}"), l.consistency.clone()));
        }
        let values = to_vec(Tensor::cat(
            tensors.iter().map(|(_, t)| t.clone()).collect(),
            0,
        ));
        tensors
            .into_iter()
            .zip(values)
            .map(|((k, _), v)| (k, v as f64))
            .collect()
    }

    /// The terms' values, without gradients.
    fn detached(&self) -> Losses {
        self.zip_with(self, |a, _| a.detach())
    }

    /// The term-by-term sum of two networks' values (the student's and the teacher's), without
    /// gradients: a tracked sum would join the two networks' graphs.
    fn plus(&self, other: &Losses) -> Losses {
        self.zip_with(other, |a, b| a.detach() + b.detach())
    }

    fn zip_with(&self, other: &Losses, f: impl Fn(Tensor<1>, Tensor<1>) -> Tensor<1>) -> Losses {
        let f = |a: &Tensor<1>, b: &Tensor<1>| f(a.clone(), b.clone());
        Losses {
            scales: self
                .scales
                .iter()
                .zip(&other.scales)
                .map(|(a, b)| ScaleLosses {
                    reprojection: f(&a.reprojection, &b.reprojection),
                    consistency: f(&a.consistency, &b.consistency),
                    loss: f(&a.loss, &b.loss),
                })
                .collect(),
            total: f(&self.total, &other.total),
        }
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

/// N(0, 1e-5) noise of one loss scale, each sample's drawn from its own seed, so that the draw
/// does not depend on how a batch is split or on the device.
///
/// # Shapes
/// - output: `dims`, `[batch, 1, h, w]`
fn tie_break_noise(seeds: &[u64], scale: usize, dims: [usize; 4], device: &Device) -> Tensor<4> {
    let per_sample = dims[1] * dims[2] * dims[3];
    let mut values = Vec::with_capacity(seeds.len() * per_sample);
    for &seed in seeds {
        let mut rng = StdRng::seed_from_u64(seed ^ (scale as u64).wrapping_mul(0x51_7cc1_b727));
        values.extend((0..per_sample).map(|_| rng.sample::<f32, _>(StandardNormal) * 1e-5));
    }
    Tensor::from_data(TensorData::new(values, dims), device)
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

/// Collects the L2 norm of each parameter's gradient under its official name.
struct GradNorms<'a> {
    grads: &'a Gradients,
    net: NetworkFile,
    out: BTreeMap<String, f64>,
}

impl PathVisitor for GradNorms<'_> {
    fn float<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
        if let Some(grad) = param.val().grad(self.grads) {
            let norm: f32 = grad.powi_scalar(2).sum().sqrt().into_scalar();
            let name = format!("{}.{}", self.net.stem, official_name(path, self.net));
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
        paths::visit(&models.encoder, norms(ENCODER)).out,
        paths::visit(&models.depth, norms(DEPTH)).out,
        paths::visit(&models.pose.encoder, norms(POSE_ENCODER)).out,
        paths::visit(&models.pose.decoder, norms(POSE)).out,
        paths::visit(&models.mono.encoder, norms(MONO_ENCODER)).out,
        paths::visit(&models.mono.decoder, norms(MONO_DEPTH)).out,
    ]
    .into_iter()
    .flatten()
    .collect()
}
