//! One ManyDepth training step: poses, the teacher and its loss, the student with its cost
//! volume and consistency loss, and the adaptive depth-bin update. No global state: the same
//! function can be wrapped by a multi-device or data-parallel strategy.

use std::collections::BTreeMap;

use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Distribution, Tensor};

use super::options::TrainOptions;
use crate::geometry::{backproject, disp_to_depth, grid_sample_border, project};
use crate::infer::resize_bilinear;
use crate::loss::{
    automask, combine_sources, matching_mask, mean_normalised, reprojection_loss, smooth_loss,
};
use crate::model::depth_decoder::DepthDecoder;
use crate::model::matching_encoder::{
    depth_bins, Lookup, MatchingIntrinsics, ResnetEncoderMatching,
};
use crate::model::{pose_matrix, MonoDepth, PoseNet};

/// The networks being trained.
#[derive(burn::module::Module, Debug)]
pub struct TrainModels {
    pub encoder: ResnetEncoderMatching,
    pub depth: DepthDecoder,
    pub pose: PoseNet,
    pub mono: MonoDepth,
}

/// One frame of a batch: the plain pyramid (for the losses) and the colour-augmented full-scale
/// image (for the networks).
#[derive(Debug, Clone)]
pub struct FrameImages {
    /// (B,3,H/2^s,W/2^s) for s = 0..3.
    pub color: Vec<Tensor<4>>,
    pub color_aug: Tensor<4>,
}

#[derive(Debug, Clone)]
pub struct Batch {
    /// Keyed by frame offset (0 is the current frame).
    pub frames: BTreeMap<i32, FrameImages>,
    /// Intrinsics (B,4,4) and inverses for each scale.
    pub k: Vec<Tensor<3>>,
    pub inv_k: Vec<Tensor<3>>,
}

/// The cost volume's depth range, learned from the teacher.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Trackers {
    pub min_depth: f64,
    pub max_depth: f64,
}

impl Default for Trackers {
    fn default() -> Self {
        Self {
            min_depth: 0.1,
            max_depth: 10.0,
        }
    }
}

/// Per-sample matching augmentation (p = 0.25 each in training).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatchingAugmentation {
    None,
    /// The lookup frames are replaced by the plain current frame; the estimated pose is kept.
    StaticCamera,
    /// All poses zero: no cost volume.
    ZeroCostVolume,
}

/// Loss terms of one scale, teacher and student summed as the published trainer logs them.
#[derive(Debug, Clone)]
pub struct ScaleLosses {
    pub reprojection: Tensor<1>,
    /// The student's consistency loss.
    pub consistency: Tensor<1>,
    pub loss: Tensor<1>,
}

#[derive(Debug, Clone)]
pub struct Losses {
    pub scales: Vec<ScaleLosses>,
    pub total: Tensor<1>,
}

/// What a step produced besides its losses.
pub struct StepOutputs {
    pub losses: Losses,
    pub trackers: Trackers,
    /// Student and teacher disparities, 4 scales each.
    pub disp: [Tensor<4>; 4],
    pub mono_disp: [Tensor<4>; 4],
    pub cam_t_cam: BTreeMap<i32, Tensor<3>>,
    /// The no-gradient poses the cost volume used (B,4,4), by lookup frame.
    pub relative_poses: BTreeMap<i32, Tensor<3>>,
    /// At full resolution (B,H,W).
    pub lowest_cost: Tensor<3>,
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
    /// The teacher: automasking against the unwarped sources (unless disabled).
    Teacher,
    /// The student: the reprojection where the cost volume is trusted and no augmentation was
    /// applied, the consistency loss to the teacher's depth elsewhere.
    Student {
        consistency_mask: Tensor<4>,
        augmentation: Tensor<4>,
        mono_depth: &'a [Tensor<4>],
    },
}

pub struct StepContext<'a> {
    pub options: &'a TrainOptions,
    pub trackers: Trackers,
    /// False once the teacher and pose networks are frozen.
    pub train_teacher_and_pose: bool,
    /// One per sample.
    pub augmentation: &'a [MatchingAugmentation],
}

impl TrainModels {
    /// Runs the step; the caller does `losses.total.backward()` and the optimiser.
    pub fn step(&self, batch: &Batch, ctx: &StepContext) -> StepOutputs {
        let opts = ctx.options;
        let aug = |f: i32| batch.frames[&f].color_aug.clone();
        let detach_unless_training = |t: Tensor<3>| {
            if ctx.train_teacher_and_pose {
                t
            } else {
                t.detach()
            }
        };

        // Poses for the loss, in temporal order: cat[I-1, I0] inverted, cat[I0, I1].
        let mut cam_t_cam = BTreeMap::new();
        for &f in &opts.frame_ids[1..] {
            let out = if f < 0 {
                self.pose.forward(aug(f), aug(0))
            } else {
                self.pose.forward(aug(0), aug(f))
            };
            cam_t_cam.insert(f, detach_unless_training(pose_matrix(&out, f < 0)));
        }

        // Poses for matching, without gradients, chained 0 -> -1 -> -2; zero where the lookup
        // image is black (a missing frame).
        let matching_ids = opts.matching_ids();
        let mut relative_poses: BTreeMap<i32, Tensor<3>> = BTreeMap::new();
        for &fi in &matching_ids[1..] {
            let (step, link) = if fi < 0 {
                (
                    pose_matrix(&self.pose.forward(aug(fi), aug(fi + 1)), true),
                    fi + 1,
                )
            } else {
                (
                    pose_matrix(&self.pose.forward(aug(fi - 1), aug(fi)), false),
                    fi - 1,
                )
            };
            let pose = match relative_poses.get(&link) {
                Some(prev) if link != 0 => step.matmul(prev.clone()),
                _ => step,
            };
            let present = aug(fi)
                .sum_dim(3)
                .sum_dim(2)
                .sum_dim(1)
                .not_equal_elem(0.0)
                .float(); // (B,1,1,1)
            let [b, _, _, _] = present.dims();
            relative_poses.insert(fi, (pose * present.reshape([b, 1, 1])).detach());
        }

        // The teacher.
        let mono_disp = self.mono.forward(aug(0));
        let mono_disp = if ctx.train_teacher_and_pose {
            mono_disp
        } else {
            mono_disp.map(|d| d.detach())
        };
        let mono = self.reconstruct(batch, &mono_disp, &cam_t_cam, false, opts);
        let mono_losses = self.losses(batch, &mono_disp, &mono, Masking::Teacher, opts);

        // Matching augmentation, then the student.
        let current = batch.frames[&0].color[0].clone();
        let device = current.device();
        let [b, _, h, w] = current.dims();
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
        let lookup_ids = &matching_ids[1..];
        let n = lookup_ids.len();
        let images = Tensor::stack::<5>(lookup_ids.iter().map(|&f| aug(f)).collect(), 1);
        let s5 = static_cam.clone().reshape([b, 1, 1, 1, 1]);
        let images = images * s5.clone().neg().add_scalar(1.0)
            + current.clone().unsqueeze_dim::<5>(1).repeat_dim(1, n) * s5;
        let poses = Tensor::stack::<4>(
            lookup_ids
                .iter()
                .map(|f| relative_poses[f].clone())
                .collect(),
            1,
        );
        let poses = poses * zero_cv.clone().reshape([b, 1, 1, 1]).neg().add_scalar(1.0);
        let augmentation = (static_cam + zero_cv).reshape([b, 1, 1, 1]);

        let bins = depth_bins(
            ctx.trackers.min_depth,
            ctx.trackers.max_depth,
            opts.num_depth_bins,
            opts.depth_binning,
        );
        let intrinsics = MatchingIntrinsics {
            k: batch.k[2].clone(),
            inv_k: batch.inv_k[2].clone(),
        };
        let matching =
            self.encoder
                .forward(aug(0), Some(Lookup { images, poses }), &intrinsics, &bins);
        let disp = self.depth.forward(&matching.features);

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
        if !opts.disable_motion_masking {
            consistency_mask =
                consistency_mask * matching_mask(mono.depth[0].clone(), lowest_cost.clone());
        }
        let student = self.reconstruct(batch, &disp, &cam_t_cam, true, opts);
        let student_losses = self.losses(
            batch,
            &disp,
            &student,
            Masking::Student {
                consistency_mask: consistency_mask.clone(),
                augmentation,
                mono_depth: &mono.depth,
            },
            opts,
        );

        let losses = if ctx.train_teacher_and_pose {
            student_losses.plus(mono_losses)
        } else {
            student_losses
        };
        let trackers = if ctx.train_teacher_and_pose {
            update_trackers(ctx.trackers, &mono.depth[0], opts.min_depth)
        } else {
            ctx.trackers
        };
        StepOutputs {
            losses,
            trackers,
            disp,
            mono_disp,
            cam_t_cam,
            relative_poses,
            lowest_cost: lowest_cost.squeeze_dim::<3>(1),
            consistency_mask: consistency_mask.squeeze_dim::<3>(1),
        }
    }

    /// Depth at each scale and the sources warped into the current frame with it.
    fn reconstruct(
        &self,
        batch: &Batch,
        disp: &[Tensor<4>; 4],
        cam_t_cam: &BTreeMap<i32, Tensor<3>>,
        student: bool,
        opts: &TrainOptions,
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
            let (_, d) = disp_to_depth(d, opts.min_depth, opts.max_depth);
            let [_, _, sh, sw] = d.dims();
            let points = backproject(d.clone(), batch.inv_k[source_scale].clone());
            let frames = opts.frame_ids[1..]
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
        opts: &TrainOptions,
    ) -> Losses {
        let mut scales = vec![];
        let mut total: Option<Tensor<1>> = None;
        for (i, &scale) in opts.scales.iter().enumerate() {
            let source_scale = if opts.v1_multiscale { scale } else { 0 };
            let target = batch.frames[&0].color[source_scale].clone();
            let per_source = rec.warped[i]
                .iter()
                .map(|p| reprojection_loss(p.clone(), target.clone(), !opts.no_ssim))
                .collect();
            let reprojection = combine_sources(per_source, opts.avg_reprojection);
            let device = target.device();
            let (mask, consistency) = match &masking {
                Masking::Teacher if !opts.disable_automasking => {
                    let identity = opts.frame_ids[1..]
                        .iter()
                        .map(|f| {
                            reprojection_loss(
                                batch.frames[f].color[source_scale].clone(),
                                target.clone(),
                                !opts.no_ssim,
                            )
                        })
                        .collect();
                    let identity = combine_sources(identity, opts.avg_reprojection);
                    // Noise breaks ties between equal losses (e.g. black borders).
                    let noise =
                        Tensor::random(identity.shape(), Distribution::Normal(0.0, 1.0), &device)
                            .mul_scalar(1e-5);
                    (automask(reprojection.clone(), identity + noise), None)
                }
                Masking::Teacher => (reprojection.ones_like(), None),
                Masking::Student {
                    consistency_mask,
                    augmentation,
                    mono_depth,
                } => {
                    let mut mask = reprojection.ones_like();
                    if !opts.disable_motion_masking {
                        mask = mask * consistency_mask.clone();
                    }
                    if !opts.no_matching_augmentation {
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
    /// Term-by-term sum (the student's and the teacher's).
    fn plus(self, other: Losses) -> Losses {
        Losses {
            scales: self
                .scales
                .into_iter()
                .zip(other.scales)
                .map(|(a, b)| ScaleLosses {
                    reprojection: a.reprojection + b.reprojection,
                    consistency: a.consistency + b.consistency,
                    loss: a.loss + b.loss,
                })
                .collect(),
            total: self.total + other.total,
        }
    }
}

/// The EMA (momentum 0.99) of the teacher's batch-mean per-image min (x0.9, floored at
/// `min_depth`) and max (x1.1) depth.
fn update_trackers(trackers: Trackers, mono_depth: &Tensor<4>, min_depth: f64) -> Trackers {
    let d = mono_depth.clone().detach();
    let [b, _, _, _] = d.dims();
    let flat = d.reshape([b as i32, -1]);
    let lo: f32 = flat.clone().min_dim(1).mean().into_scalar();
    let hi: f32 = flat.max_dim(1).mean().into_scalar();
    let lo = (lo as f64 * 0.9).max(min_depth);
    let hi = hi as f64 * 1.1;
    Trackers {
        min_depth: trackers.min_depth * 0.99 + lo * 0.01,
        max_depth: trackers.max_depth * 0.99 + hi * 0.01,
    }
}
