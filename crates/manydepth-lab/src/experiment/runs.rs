//! One run of the experiment: a variant from a seed, trained stage by stage to each scored
//! step and scored there in every mode (each score cached in `eval/`), until its last step or
//! until it goes off track.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use manydepth::{Device, Mode};
use manydepth_cli::progress::Bar;
use manydepth_io::output::atomic_write;
use manydepth_train::eval::metrics::Scaling;
use manydepth_train::eval::{run_eval, EvalRequest, EvalSplit};
use manydepth_train::run_train;
use manydepth_train::trainer::checkpoint::{last_checkpoint, save_folder_atomically, TrainState};

use super::{CurvePoint, ExperimentOptions, OffTrack, Prepared, Score, Scored, SeedRun, Variant};

/// The networks a seed's training starts from (the same for every variant).
pub(super) fn untrained_dir(opts: &ExperimentOptions, seed: u64) -> PathBuf {
    opts.out
        .join(format!("runs/untrained_seed{seed}/weights_0"))
}

/// Seconds this experiment has spent training a run, over all invocations.
fn timing_file(opts: &ExperimentOptions, variant: Variant, seed: u64) -> PathBuf {
    opts.run_dir(variant, seed).join("experiment_seconds.json")
}

fn seconds_so_far(opts: &ExperimentOptions, variant: Variant, seed: u64) -> f64 {
    std::fs::read_to_string(timing_file(opts, variant, seed))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(0.0)
}

/// The run's newest checkpoint and its state.
fn checkpoint_at(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
) -> Result<Option<(PathBuf, TrainState)>> {
    let Some((_, dir)) = last_checkpoint(&opts.run_dir(variant, seed).join("models")) else {
        return Ok(None);
    };
    let state = TrainState::read(&dir)?;
    Ok(Some((dir, state)))
}

/// Trains a run on to `step` (resuming), returning its checkpoint there.
fn train_to(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
    step: usize,
    device: &Device,
) -> Result<PathBuf> {
    if let Some((dir, state)) = checkpoint_at(opts, variant, seed)? {
        if state.step >= step {
            return Ok(dir);
        }
    }
    eprintln!("training {} (seed {seed}) to step {step}", variant.name());
    let before = seconds_so_far(opts, variant, seed);
    let start = Instant::now();
    let summary = run_train(
        &opts.train_options(variant, seed, step),
        std::slice::from_ref(device),
        &mut Bar::default(),
    )?;
    let seconds = before + start.elapsed().as_secs_f64();
    atomic_write(
        &timing_file(opts, variant, seed),
        seconds.to_string().as_bytes(),
    )?;
    summary
        .last_checkpoint
        .context("training wrote no checkpoint")
}

/// Copies a checkpoint's networks (not its resume state) to `best`, replacing what is there.
fn keep_best(checkpoint: &Path, best: &Path) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| manydepth_train::Error::Io { path, source }
    };
    save_folder_atomically(best, |tmp| {
        std::fs::create_dir_all(tmp).map_err(io(tmp))?;
        for entry in std::fs::read_dir(checkpoint).map_err(io(checkpoint))? {
            let path = entry.map_err(io(checkpoint))?.path();
            if path.is_file() {
                let to = tmp.join(path.file_name().unwrap_or_default());
                std::fs::copy(&path, &to).map_err(io(&to))?;
            }
        }
        Ok(())
    })?;
    Ok(())
}

/// The file of one score.
fn score_file(opts: &ExperimentOptions, name: &str, step: usize, scored: Scored) -> PathBuf {
    opts.out
        .join("eval")
        .join(format!("{name}_step{step}_{}.json", scored.name()))
}

/// The scores `scored` of a model at one step, where an earlier invocation wrote them all.
fn cached(
    opts: &ExperimentOptions,
    name: &str,
    step: usize,
    scored: &[Scored],
) -> Option<CurvePoint> {
    let scores = scored
        .iter()
        .map(|&scored| {
            let text = std::fs::read_to_string(score_file(opts, name, step, scored)).ok()?;
            let report = serde_json::from_str(&text).ok()?;
            Some(Score { scored, report })
        })
        .collect::<Option<Vec<_>>>()?;
    Some(CurvePoint {
        step,
        scores,
        automask_share: None,
    })
}

/// Why a scored step is off track, where it is: the variant's headline abs_rel above the
/// untrained networks' by more than `margin`, or the image's top third predicted far nearer
/// than its bottom (the collapse of the unstable recipes: a street's top is far).
pub fn off_track(
    variant: Variant,
    untrained: &CurvePoint,
    point: &CurvePoint,
    margin: f64,
) -> Option<String> {
    let headline = variant.headline();
    let now = point.get(headline)?;
    let before = untrained.get(headline)?.metrics?.abs_rel;
    let after = now.metrics?.abs_rel;
    if after > before + margin {
        return Some(format!(
            "{} abs_rel {after:.3}, more than {margin} above the untrained networks' {before:.3}",
            headline.name()
        ));
    }
    let d = now.diagnostics?;
    (d.disparity_top_third > 1.5 * d.disparity_bottom_third).then(|| {
        format!(
            "the top third predicted nearer than the bottom (mean disparity {:.3} against {:.3})",
            d.disparity_top_third, d.disparity_bottom_third
        )
    })
}

fn off_track_file(opts: &ExperimentOptions, variant: Variant, seed: u64) -> PathBuf {
    opts.run_dir(variant, seed).join("off_track.json")
}

/// The teacher's automask share at the last training step logged up to `step` (the run's
/// `log.jsonl`; none where nothing was logged).
fn automask_share(
    opts: &ExperimentOptions,
    variant: Variant,
    seed: u64,
    step: usize,
) -> Option<f64> {
    let text = std::fs::read_to_string(opts.run_dir(variant, seed).join("log.jsonl")).ok()?;
    text.lines()
        .filter_map(|line| serde_json::from_str::<serde_json::Value>(line).ok())
        .filter(|v| v["step"].as_u64().is_some_and(|s| s as usize <= step))
        .filter_map(|v| v["automask_share"].as_f64())
        .next_back()
}

/// What the runs of one invocation share: the options, the prepared data and the device.
pub struct Runner<'a> {
    /// The experiment's options.
    pub opts: &'a ExperimentOptions,
    /// The data set, its test split and ground truth.
    pub prepared: &'a Prepared,
    /// Where the networks run.
    pub device: &'a Device,
}

impl Runner<'_> {
    /// The scores `scored` of a model folder at one step, each kept in `eval/` for later
    /// invocations. `true_poses`: the gt-pose control's cost volume from the true poses,
    /// scaled.
    fn score(
        &self,
        name: &str,
        model: &Path,
        step: usize,
        scored: &[Scored],
        true_poses: Option<f64>,
    ) -> Result<CurvePoint> {
        let (opts, prepared) = (self.opts, self.prepared);
        let mut scores = vec![];
        for &scored in scored {
            let req = EvalRequest {
                model: model.to_path_buf(),
                data_path: opts.data_dir(),
                split: EvalSplit::EigenBenchmark,
                lines_file: prepared.lines_file.clone(),
                gt: prepared.gt.clone(),
                mode: match scored {
                    Scored::Network(mode) => mode,
                    Scored::Teacher => Mode::Multi,
                },
                mono_at_start: false,
                eval_teacher: scored == Scored::Teacher,
                scaling: Scaling {
                    median: true,
                    factor: 1.0,
                },
                save_pred_disps: None,
                save_error_maps: (step == opts.steps && scored == Scored::Network(Mode::Multi))
                    .then(|| opts.out.join("error_maps").join(name)),
                error_maps: 6,
                json: Some(score_file(opts, name, step, scored)),
                ttr_steps: 0,
                moving_masks: true,
                frame_stride: opts.frame_stride,
                true_poses,
            };
            let report = run_eval(&req, self.device, &mut Bar::default())?;
            scores.push(Score { scored, report });
        }
        Ok(CurvePoint {
            step,
            scores,
            automask_share: None,
        })
    }

    /// The untrained networks' scores of a seed (shared by every variant), those of the
    /// variant's kind.
    fn untrained(&self, variant: Variant, seed: u64) -> Result<CurvePoint> {
        let name = format!("untrained_seed{seed}");
        let mut point = match cached(self.opts, &name, 0, &Scored::ALL) {
            Some(point) => point,
            None => {
                let dir = untrained_dir(self.opts, seed);
                self.score(&name, &dir, 0, &Scored::ALL, None)?
            }
        };
        point
            .scores
            .retain(|s| variant.scored().contains(&s.scored));
        Ok(point)
    }

    /// Trains a run on to `step` and scores it there; keeps the best networks; returns the
    /// scores and, where it went off track there, why (recorded in the run's folder).
    fn train_and_score(
        &self,
        variant: Variant,
        seed: u64,
        step: usize,
        curve: &[CurvePoint],
    ) -> Result<(CurvePoint, Option<OffTrack>)> {
        let opts = self.opts;
        let name = ExperimentOptions::run_name(variant, seed);
        let dir = train_to(opts, variant, seed, step, self.device)?;
        let state = TrainState::read(&dir)?;
        if state.step != step {
            bail!(
                "{}: at step {}, where the experiment scores step {step} (remove the run to redo \
                 it)",
                dir.display(),
                state.step
            );
        }
        let true_poses = (variant == Variant::GtPose).then_some(opts.gt_pose_scale);
        let point = self.score(&name, &dir, step, variant.scored(), true_poses)?;
        let headline = |p: &CurvePoint| {
            p.get(variant.headline())
                .and_then(|r| r.metrics)
                .map_or(f64::INFINITY, |m| m.abs_rel)
        };
        if curve[1..].iter().all(|p| headline(&point) < headline(p)) {
            keep_best(&dir, &opts.run_dir(variant, seed).join("best"))?;
        }
        let reason = match opts.keep_off_track {
            true => None,
            false => off_track(variant, &curve[0], &point, opts.off_track_margin),
        };
        let stopped = reason.map(|reason| OffTrack { step, reason });
        if let Some(record) = &stopped {
            eprintln!(
                "{name}: off track at step {step} ({}): stopped, not trained further",
                record.reason
            );
            let file = off_track_file(opts, variant, seed);
            atomic_write(&file, serde_json::to_string(record)?.as_bytes())?;
        }
        Ok((point, stopped))
    }

    /// A variant from a seed: trained to each evaluation step in turn and scored there (or
    /// read back where scored before), until the last step or until it goes off track.
    /// Without `train`, only what is already scored is reported.
    pub fn seed_run(&self, variant: Variant, seed: u64, train: bool) -> Result<Option<SeedRun>> {
        let opts = self.opts;
        let name = ExperimentOptions::run_name(variant, seed);
        let record = off_track_file(opts, variant, seed);
        let recorded: Option<OffTrack> = std::fs::read_to_string(&record)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
        // An earlier invocation's stop binds only while runs are stopped: with
        // --keep-off-track the run goes on from its checkpoint there (its curve keeps the
        // scores that stopped it).
        let mut stopped = match (recorded, opts.keep_off_track && train) {
            (Some(s), true) => {
                eprintln!(
                    "{name}: off track at step {} ({}); going on (--keep-off-track)",
                    s.step, s.reason
                );
                std::fs::remove_file(&record)?;
                None
            }
            (recorded, _) => recorded,
        };
        let mut curve = vec![self.untrained(variant, seed)?];
        for step in opts.eval_steps() {
            if stopped.as_ref().is_some_and(|s| step > s.step) {
                break;
            }
            let point = match cached(opts, &name, step, variant.scored()) {
                Some(point) => point,
                None if !train => return Ok(None),
                None => {
                    let (point, off) = self.train_and_score(variant, seed, step, &curve)?;
                    stopped = stopped.or(off);
                    point
                }
            };
            let point = CurvePoint {
                automask_share: automask_share(opts, variant, seed, step),
                ..point
            };
            if train {
                eprintln!("{name} step {step}: {}", point.summary(variant));
            }
            curve.push(point);
        }
        let state = checkpoint_at(opts, variant, seed)?.map(|(_, s)| s);
        Ok(Some(SeedRun {
            variant,
            seed,
            steps: curve.last().map_or(0, |p| p.step),
            teacher_frozen_at: state.and_then(|s| s.teacher_frozen_at),
            seconds: seconds_so_far(opts, variant, seed),
            curve,
            off_track: stopped,
        }))
    }
}
