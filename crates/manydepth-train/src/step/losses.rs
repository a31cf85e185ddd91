//! The step's losses: the sources warped into the current frame with each network's depth, the
//! photometric reprojection with the teacher's automasking or the student's consistency mask,
//! smoothness, and the supervised control's scale-invariant log loss.

use std::collections::BTreeMap;

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};
use manydepth::geometry::{backproject, project};
use manydepth::image::resize_bilinear;
use manydepth::to_vec;
use manydepth::train_ops::grid_sample_border;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use rand_distr::StandardNormal;

use super::{StepConfig, StepContext, StepOutputs, TrainModels};
use crate::data::batch::Batch;
use crate::loss::{automask, combine_sources, mean_normalised, reprojection_loss, smooth_loss};

/// The weight of the squared mean in the scale-invariant log loss (Eigen et al.'s lambda):
/// 1 would ignore the overall scale entirely; 0.85, as most supervised depth networks use,
/// keeps a little of it so that the depths stay in the output range.
const SILOG_LAMBDA: f64 = 0.85;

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
    /// While the teacher trains with automasking: the share of full-resolution pixels where
    /// its reprojection beats the unwarped sources and is kept, `[1]`.
    pub automask_share: Option<Tensor<1>>,
}

/// Per-scale depth and warped sources of one network's disparities.
pub(super) struct Reconstruction {
    pub(super) depth: Vec<Tensor<4>>,
    /// warped[scale][i] for the i-th loss source frame.
    pub(super) warped: Vec<Vec<Tensor<4>>>,
}

/// How the losses of one network treat pixels.
#[allow(clippy::large_enum_variant)] // built once per loss call
pub(super) enum Masking<'a> {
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

impl TrainModels {
    /// Depth at each scale and the sources warped into the current frame with it.
    pub(super) fn reconstruct(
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

    pub(super) fn losses(
        &self,
        batch: &Batch,
        disp: &[Tensor<4>; 4],
        rec: &Reconstruction,
        masking: Masking,
        opts: &StepConfig,
    ) -> Losses {
        let mut scales = vec![];
        let mut total: Option<Tensor<1>> = None;
        let mut automask_share = None;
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
                    let identity = identity_loss(batch, &target, source_scale, opts);
                    // Noise breaks ties between equal losses (e.g. black borders).
                    let noise = tie_break_noise(noise_seeds, scale, identity.dims(), &device);
                    let mask = automask(reprojection.clone(), identity + noise);
                    if source_scale == 0 && automask_share.is_none() {
                        automask_share = Some(mask.clone().mean().detach());
                    }
                    (mask, None)
                }
                Masking::Teacher { .. } => (reprojection.ones_like(), None),
                Masking::Student {
                    consistency_mask,
                    augmentation,
                    mono_depth,
                } => {
                    let mask = student_mask(
                        reprojection.ones_like(),
                        consistency_mask,
                        augmentation,
                        opts,
                    );
                    let elsewhere = mask.clone().neg().add_scalar(1.0);
                    let quantity = |d: &Tensor<4>| opts.consistency_on.of(d.clone());
                    let gap = (quantity(&rec.depth[i]) - quantity(&mono_depth[i]).detach()).abs();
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
        Losses {
            scales,
            total,
            automask_share,
        }
    }

    /// The supervised control's step: the teacher's depth against the true depth, by the
    /// scale-invariant log loss at every loss scale (see [`Supervision::GroundTruthDepth`]).
    pub(super) fn depth_supervised(&self, batch: &Batch, ctx: &StepContext) -> StepOutputs {
        let opts = ctx.config;
        let truth =
            batch.truth.depth.clone().expect(
                "the loader reads the true depth for this control (StepConfig::truth_needs)",
            );
        let mono_disp = self.mono.forward(batch.frames[&0].color_aug.clone());
        let [_, _, h, w] = truth.dims();
        let valid = truth.clone().greater_elem(0.0).float();
        let count = valid.clone().sum().add_scalar(1e-7);
        // log(0) never counts: those pixels get a harmless 1 m before the mask removes them.
        let log_truth = (truth + valid.clone().neg().add_scalar(1.0)).log();
        let mut scales = vec![];
        let mut total: Option<Tensor<1>> = None;
        for &scale in &opts.scales {
            let disp = resize_bilinear(mono_disp[scale].clone(), h, w);
            let (_, depth) = opts.depth.disp_to_depth(disp);
            let gap = (depth.log() - log_truth.clone()) * valid.clone();
            let mean = gap.clone().sum() / count.clone();
            let mean_square = gap.powi_scalar(2).sum() / count.clone();
            let loss = mean_square - mean.powi_scalar(2).mul_scalar(SILOG_LAMBDA);
            let zero = || Tensor::zeros([1], &loss.device());
            total = Some(match total {
                Some(t) => t + loss.clone(),
                None => loss.clone(),
            });
            scales.push(ScaleLosses {
                reprojection: zero(),
                consistency: zero(),
                loss,
            });
        }
        let total = total
            .expect("at least one scale")
            .div_scalar(opts.scales.len() as f64);
        let losses = Losses {
            scales,
            total: total.clone(),
            automask_share: None,
        };
        StepOutputs {
            losses: losses.detached(),
            student_objective: None,
            teacher_objective: Some(total),
            bin_targets: None,
            mono_disp,
            student: None,
        }
    }

    /// The true-depth control's step: the pose network alone, by the teacher's photometric
    /// loss through the true depth times `depth_scale` (see [`Supervision::PoseByTrueDepth`]).
    pub(super) fn pose_by_true_depth(
        &self,
        batch: &Batch,
        ctx: &StepContext,
        depth_scale: f64,
    ) -> StepOutputs {
        let opts = ctx.config;
        let truth =
            batch.truth.depth.clone().expect(
                "the loader reads the true depth for this control (StepConfig::truth_needs)",
            );
        // The disparity of the scaled truth, of the far end of the range where there is no
        // truth (0 there), at each scale's resolution.
        let none = truth.clone().equal_elem(0.0).float();
        let depth = truth.mul_scalar(depth_scale) + none.mul_scalar(opts.depth.max);
        let disp = opts.depth.depth_to_disp(depth);
        let [_, _, h, w] = batch.frames[&0].color[0].dims();
        let disp: [Tensor<4>; 4] = std::array::from_fn(|s| {
            interpolate(
                disp.clone(),
                InterpolateOptions::new(InterpolateMode::Nearest)
                    .with_align_corners(false)
                    .with_output_size([h >> s, w >> s]),
            )
        });
        let cam_t_cam = self.loss_poses(batch, ctx);
        let rec = self.reconstruct(batch, &disp, &cam_t_cam, false, opts);
        let masking = Masking::Teacher {
            noise_seeds: ctx.noise_seeds,
        };
        let losses = self.losses(batch, &disp, &rec, masking, opts);
        StepOutputs {
            teacher_objective: Some(losses.total.clone()),
            losses: losses.detached(),
            student_objective: None,
            bin_targets: None,
            mono_disp: disp,
            student: None,
        }
    }
}

impl Losses {
    /// The terms under the published names (`loss`, `loss/0`, `reproj_loss/0`,
    /// `consistency_loss/0`, ...) and, where there is one, the automasking's `automask_share`,
    /// read back in one transfer.
    pub fn scalars(&self) -> Vec<(String, f64)> {
        let mut tensors = vec![("loss".to_string(), self.total.clone())];
        for (s, l) in self.scales.iter().enumerate() {
            tensors.push((format!("loss/{s}"), l.loss.clone()));
            tensors.push((format!("reproj_loss/{s}"), l.reprojection.clone()));
            tensors.push((format!("consistency_loss/{s}"), l.consistency.clone()));
        }
        if let Some(share) = &self.automask_share {
            tensors.push(("automask_share".to_string(), share.clone()));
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
    pub(super) fn detached(&self) -> Losses {
        self.zip_with(self, |a, _| a.detach())
    }

    /// The term-by-term sum of two networks' values (the student's and the teacher's), without
    /// gradients: a tracked sum would join the two networks' graphs.
    pub(super) fn plus(&self, other: &Losses) -> Losses {
        self.zip_with(other, |a, b| a.detach() + b.detach())
    }

    /// Term by term; the automask share is whichever side has one (the teacher's).
    fn zip_with(&self, other: &Losses, f: impl Fn(Tensor<1>, Tensor<1>) -> Tensor<1>) -> Losses {
        let f = |a: &Tensor<1>, b: &Tensor<1>| f(a.clone(), b.clone());
        let automask_share = self
            .automask_share
            .as_ref()
            .or(other.automask_share.as_ref())
            .map(|t| t.clone().detach());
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
            automask_share,
        }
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

/// The photometric loss of the sources left in place (no warp), combined as the reprojection
/// is: automasking keeps a pixel where warping does better than standing still.
fn identity_loss(
    batch: &Batch,
    target: &Tensor<4>,
    source_scale: usize,
    opts: &StepConfig,
) -> Tensor<4> {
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
    combine_sources(identity, opts.avg_reprojection)
}

/// The student's reprojection mask: `ones` times the consistency mask (motion masking) and
/// without the samples whose matching was augmented.
fn student_mask(
    ones: Tensor<4>,
    consistency_mask: &Tensor<4>,
    augmentation: &Tensor<4>,
    opts: &StepConfig,
) -> Tensor<4> {
    let mut mask = ones;
    if opts.motion_masking {
        // With the losses at each scale's own resolution (v1), the mask is taken down to it;
        // the published code multiplies the full-resolution mask there and fails on the shapes.
        let [_, _, sh, sw] = mask.dims();
        let consistency = match consistency_mask.dims() {
            [_, _, ch, cw] if (ch, cw) != (sh, sw) => interpolate(
                consistency_mask.clone(),
                InterpolateOptions::new(InterpolateMode::Nearest)
                    .with_align_corners(false)
                    .with_output_size([sh, sw]),
            ),
            _ => consistency_mask.clone(),
        };
        mask = mask * consistency;
    }
    if opts.matching_augmentation {
        mask = mask * augmentation.clone().neg().add_scalar(1.0);
    }
    mask
}
