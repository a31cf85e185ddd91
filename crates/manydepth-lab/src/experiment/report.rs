//! The experiment's statistics over seeds and its findings with their uncertainty.

use std::collections::BTreeSet;

use manydepth::Mode;
use manydepth_train::eval::metrics::DepthMetrics;
use manydepth_train::eval::EvalReport;

use super::{Scored, SeedRun, Variant};

/// A mean over seeds with its sample standard deviation.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Stat {
    /// The mean.
    pub mean: f64,
    /// The sample standard deviation (0 with one seed).
    pub std: f64,
    /// How many seeds.
    pub n: usize,
}

impl Stat {
    /// The statistic of some values (none: no statistic).
    pub fn of(values: &[f64]) -> Option<Stat> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = match n {
            1 => 0.0,
            _ => values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64,
        };
        Some(Stat {
            mean,
            std: var.sqrt(),
            n,
        })
    }
}

impl std::fmt::Display for Stat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.n {
            1 => write!(f, "{:.3}", self.mean),
            _ => write!(f, "{:.3} ± {:.3}", self.mean, self.std),
        }
    }
}

/// The seeds' metrics of one variant and score at one step.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Summary {
    /// The variant.
    pub variant: Variant,
    /// What was scored.
    pub scored: Scored,
    /// The step.
    pub step: usize,
    /// abs_rel over all pixels.
    pub abs_rel: Stat,
    /// sq_rel.
    pub sq_rel: Stat,
    /// rmse.
    pub rmse: Stat,
    /// a1.
    pub a1: Stat,
    /// abs_rel on moving-object pixels.
    pub moving_abs_rel: Option<Stat>,
    /// abs_rel on static pixels.
    pub static_abs_rel: Option<Stat>,
}

/// The reports of `variant`'s seeds for `scored` at `step`, by seed.
pub fn reports(
    runs: &[SeedRun],
    variant: Variant,
    scored: Scored,
    step: usize,
) -> Vec<(u64, &EvalReport)> {
    runs.iter()
        .filter(|r| r.variant == variant)
        .filter_map(|r| Some((r.seed, r.score(step, scored)?)))
        .collect()
}

/// The steps at which any of `variant`'s seeds was scored.
pub fn scored_steps(runs: &[SeedRun], variant: Variant) -> BTreeSet<usize> {
    runs.iter()
        .filter(|r| r.variant == variant)
        .flat_map(|r| r.curve.iter().map(|p| p.step))
        .collect()
}

/// Means and spreads over seeds for every variant, score and step.
pub fn summarise(runs: &[SeedRun]) -> Vec<Summary> {
    let mut out = vec![];
    for variant in Variant::ALL {
        for step in scored_steps(runs, variant) {
            for &scored in variant.scored() {
                let reports = reports(runs, variant, scored, step);
                let metric = |f: fn(&DepthMetrics) -> f64| {
                    let v: Vec<f64> = reports
                        .iter()
                        .filter_map(|(_, r)| r.metrics.as_ref().map(f))
                        .collect();
                    Stat::of(&v)
                };
                let region = |moving: bool| {
                    let v: Vec<f64> = reports
                        .iter()
                        .filter_map(|(_, r)| match moving {
                            true => r.moving.map(|m| m.metrics.abs_rel),
                            false => r.static_pixels.map(|m| m.metrics.abs_rel),
                        })
                        .collect();
                    Stat::of(&v)
                };
                let (Some(abs_rel), Some(sq_rel), Some(rmse), Some(a1)) = (
                    metric(|m| m.abs_rel),
                    metric(|m| m.sq_rel),
                    metric(|m| m.rmse),
                    metric(|m| m.a1),
                ) else {
                    continue;
                };
                out.push(Summary {
                    variant,
                    scored,
                    step,
                    abs_rel,
                    sq_rel,
                    rmse,
                    a1,
                    moving_abs_rel: region(true),
                    static_abs_rel: region(false),
                });
            }
        }
    }
    out
}

/// How a claim came out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// The claimed side is lower by more than twice the standard error.
    Yes,
    /// The other side is lower by more than twice the standard error.
    No,
    /// The difference is within twice its standard error (or there is one seed).
    NoClearDifference,
}

/// One of the paper's claims, tested on paired per-seed differences.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Finding {
    /// The claim.
    pub claim: String,
    /// The claimed-better side and the other, as `variant score`.
    pub sides: [String; 2],
    /// The metric compared (lower is better).
    pub metric: &'static str,
    /// Each side's mean over seeds.
    pub means: [f64; 2],
    /// The mean of the per-seed differences (better side minus the other).
    pub difference: f64,
    /// Its standard error over seeds.
    pub standard_error: f64,
    /// Seeds paired.
    pub seeds: usize,
    /// How it came out.
    pub verdict: Verdict,
}

/// One side of a comparison: a variant's score on one metric, at a step or averaged per seed
/// over several.
#[derive(Clone)]
struct Side {
    variant: Variant,
    scored: Scored,
    /// The steps averaged (one for a comparison at a step).
    steps: Vec<usize>,
    label: String,
}

fn side(variant: Variant, scored: Scored, step: usize) -> Side {
    let when = if step == 0 {
        "untrained".to_string()
    } else {
        format!("step {step}")
    };
    Side {
        variant,
        scored,
        steps: vec![step],
        label: format!("{} {} ({when})", variant.name(), scored.name()),
    }
}

/// The side averaged over `steps` (at least one).
fn side_over(variant: Variant, scored: Scored, steps: &[usize]) -> Side {
    Side {
        variant,
        scored,
        steps: steps.to_vec(),
        label: format!(
            "{} {} (mean of steps {}-{})",
            variant.name(),
            scored.name(),
            steps[0],
            steps[steps.len() - 1]
        ),
    }
}

/// Each seed's value of `side`: `pick` averaged over its steps, for the seeds scored at all
/// of them.
fn per_seed(runs: &[SeedRun], side: &Side, pick: Metric) -> Vec<(u64, f64)> {
    runs.iter()
        .filter(|r| r.variant == side.variant)
        .filter_map(|r| {
            let values = side
                .steps
                .iter()
                .map(|&step| pick(r.score(step, side.scored)?))
                .collect::<Option<Vec<f64>>>()?;
            Some((r.seed, values.iter().sum::<f64>() / values.len() as f64))
        })
        .collect()
}

/// How a report is judged: one of its numbers, where it has it.
type Metric = fn(&EvalReport) -> Option<f64>;

fn compare(
    runs: &[SeedRun],
    claim: &str,
    better: Side,
    other: Side,
    metric: &'static str,
    pick: Metric,
) -> Option<Finding> {
    let b = per_seed(runs, &other, pick);
    let pairs: Vec<(f64, f64)> = per_seed(runs, &better, pick)
        .into_iter()
        .filter_map(|(seed, x)| Some((x, b.iter().find(|(s, _)| *s == seed)?.1)))
        .collect();
    if pairs.is_empty() {
        return None;
    }
    let n = pairs.len();
    let mean = |f: fn(&(f64, f64)) -> f64| pairs.iter().map(f).sum::<f64>() / n as f64;
    let diffs: Vec<f64> = pairs.iter().map(|(x, y)| x - y).collect();
    let d = Stat::of(&diffs)?;
    let se = d.std / (n as f64).sqrt();
    let verdict = match n {
        1 => Verdict::NoClearDifference,
        _ if d.mean.abs() <= 2.0 * se => Verdict::NoClearDifference,
        _ if d.mean < 0.0 => Verdict::Yes,
        _ => Verdict::No,
    };
    Some(Finding {
        claim: claim.into(),
        sides: [better.label, other.label],
        metric,
        means: [mean(|p| p.0), mean(|p| p.1)],
        difference: d.mean,
        standard_error: se,
        seeds: n,
        verdict,
    })
}

/// A report's abs_rel over all pixels (none for the odometry splits).
fn abs_rel(r: &EvalReport) -> Option<f64> {
    r.metrics.map(|m| m.abs_rel)
}

/// ManyDepth's multi-frame abs_rel against its `other` score at `step`, paired by seed.
pub fn multi_against(runs: &[SeedRun], other: Scored, step: usize) -> Option<Finding> {
    let multi = side(Variant::Manydepth, Scored::Network(Mode::Multi), step);
    let other = side(Variant::Manydepth, other, step);
    compare(runs, "", multi, other, "abs_rel", abs_rel)
}

/// The paper's claims at the final step and, where more than one step was scored after the
/// teacher froze at `freeze`, averaged per seed over those steps (the steps' noise averages
/// out, the seeds' does not), each on paired per-seed differences.
pub fn findings(runs: &[SeedRun], steps: usize, freeze: usize) -> Vec<Finding> {
    let multi = Scored::Network(Mode::Multi);
    let moving = |r: &EvalReport| r.moving.map(|m| m.metrics.abs_rel);
    let (md, nomm) = (Variant::Manydepth, Variant::NoMotionMasking);
    let ours = side(md, multi, steps);
    // (claim, the other side, metric): each against ManyDepth's multi-frame score at the end.
    let claims: [(&str, Side, &'static str, Metric); 7] = [
        ("Training helps", side(md, multi, 0), "abs_rel", abs_rel),
        (
            "Multi-frame beats its single-frame teacher",
            side(md, Scored::Teacher, steps),
            "abs_rel",
            abs_rel,
        ),
        (
            "Multi-frame beats its own mono mode (zero cost volume)",
            side(md, Scored::Network(Mode::Mono), steps),
            "abs_rel",
            abs_rel,
        ),
        (
            "Multi-frame beats static mode (I_t, I_t)",
            side(md, Scored::Network(Mode::Static), steps),
            "abs_rel",
            abs_rel,
        ),
        (
            "Motion masking lowers the error on moving objects",
            side(nomm, multi, steps),
            "moving-pixel abs_rel",
            moving,
        ),
        (
            "Motion masking lowers the error overall",
            side(nomm, multi, steps),
            "abs_rel",
            abs_rel,
        ),
        (
            "The pose network does as well as the true poses",
            side(Variant::GtPose, multi, steps),
            "abs_rel",
            abs_rel,
        ),
    ];
    claims
        .into_iter()
        .map(|(claim, other, metric, pick)| compare(runs, claim, ours.clone(), other, metric, pick))
        .chain(frozen_phase(runs, steps, freeze))
        .flatten()
        .collect()
}

/// Multi against each single-frame score, averaged per seed over the steps scored after the
/// freeze (none where fewer than two were).
fn frozen_phase(runs: &[SeedRun], steps: usize, freeze: usize) -> Vec<Option<Finding>> {
    let md = Variant::Manydepth;
    let after: Vec<usize> = scored_steps(runs, md)
        .into_iter()
        .filter(|&step| step > freeze && step <= steps)
        .collect();
    if after.len() < 2 {
        return vec![];
    }
    [
        (Scored::Teacher, "its single-frame teacher"),
        (Scored::Network(Mode::Mono), "its own mono mode"),
        (Scored::Network(Mode::Static), "static mode"),
    ]
    .into_iter()
    .map(|(other, name)| {
        compare(
            runs,
            &format!("Multi-frame beats {name} over the frozen phase"),
            side_over(md, Scored::Network(Mode::Multi), &after),
            side_over(md, other, &after),
            "abs_rel",
            abs_rel,
        )
    })
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::experiment::{CurvePoint, Score};

    /// A report whose only metric that matters is `abs_rel`.
    fn report(mode: &str, abs_rel: f64) -> EvalReport {
        let m = serde_json::json!({"abs_rel": abs_rel, "sq_rel": 0.0, "rmse": 0.0,
            "rmse_log": 0.0, "a1": 0.0, "a2": 0.0, "a3": 0.0});
        serde_json::from_value(
            serde_json::json!({"split": "eigen_benchmark", "ttr_steps": 0,
            "mode": mode, "eval_teacher": false, "frames": 1, "median_scaling": true,
            "scale_factor": 1.0, "metrics": m}),
        )
        .unwrap()
    }

    /// Seeds 0 and 1 scored at steps 0-3: multi 0.5, every other score
    /// 0.5 + (seed + 1) * step / 100.
    fn runs() -> Vec<SeedRun> {
        (0..2u64)
            .map(|seed| SeedRun {
                variant: Variant::Manydepth,
                seed,
                steps: 3,
                teacher_frozen_at: Some(1),
                seconds: 0.0,
                curve: (0..4)
                    .map(|step| CurvePoint {
                        step,
                        scores: Scored::ALL
                            .map(|scored| {
                                let gap = (seed + 1) as f64 * step as f64 / 100.0;
                                let abs_rel = match scored {
                                    Scored::Network(Mode::Multi) => 0.5,
                                    _ => 0.5 + gap,
                                };
                                let mode = if scored == Scored::Teacher {
                                    "mono"
                                } else {
                                    scored.name()
                                };
                                Score {
                                    scored,
                                    report: report(mode, abs_rel),
                                }
                            })
                            .to_vec(),
                        automask_share: None,
                    })
                    .collect(),
                off_track: None,
            })
            .collect()
    }

    #[test]
    fn frozen_phase_findings_average_each_seed_over_the_steps_after_the_freeze() {
        let runs = runs();
        let all = findings(&runs, 3, 1);
        let mono = all
            .iter()
            .find(|f| f.claim == "Multi-frame beats its own mono mode over the frozen phase")
            .expect("steps 2 and 3 follow the freeze");
        assert_eq!(mono.sides[0], "manydepth multi (mean of steps 2-3)");
        // Per seed: -(seed + 1) * 2.5 / 100, so -0.025 and -0.05.
        assert!((mono.difference + 0.0375).abs() < 1e-12, "{mono:?}");
        assert!((mono.standard_error - 0.0125).abs() < 1e-12, "{mono:?}");
        assert_eq!((mono.seeds, mono.verdict), (2, Verdict::Yes));
        // One step after the freeze is the final-step finding already: none added.
        assert!(findings(&runs, 3, 2)
            .iter()
            .all(|f| !f.claim.ends_with("over the frozen phase")));
    }
}
