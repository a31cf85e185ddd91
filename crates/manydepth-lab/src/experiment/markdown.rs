//! `results.md`: the recipe, the runs, the final table, the findings, the diagnostics and the
//! curves, from the experiment's results.

use manydepth::Mode;
use manydepth_train::eval::Diagnostics;

use super::published::PublishedRun;
use super::report::{multi_against, scored_steps, Stat, Verdict};
use super::{ExperimentResults, Scored, SeedRun, Variant};

fn cell(stat: Option<Stat>) -> String {
    stat.map_or("-".into(), |s| s.to_string())
}

/// `results.md`: the recipe, the final table, the curves (beside the published code's) with
/// their paired differences, the pictures, the findings.
pub fn markdown(results: &ExperimentResults, plots: &[(String, String)]) -> String {
    let mut s = recipe_section(results);
    s.push_str(&runs_section(results));
    s.push_str(&final_table(results));
    s.push_str(&curve_table(results));
    s.push_str(&diagnostics_table(results));
    for (description, file) in plots {
        s.push_str(&format!("\n![{description}]({file})\n"));
    }
    s.push_str(&findings_section(results));
    s
}

/// The data, the recipe and the reference lines.
fn recipe_section(results: &ExperimentResults) -> String {
    let d = &results.data.options;
    let r = &results.recipe;
    let seeds: Vec<String> = results.seeds.iter().map(u64::to_string).collect();
    let mut s = format!(
        "# ManyDepth on synthetic driving sequences\n\n\
         Data: `manydepth-lab synth`, {} sequences of {} frames rendered at {}x{} (data seed {}), {} \
         test frames from {} held-out sequences; eigen_benchmark protocol (every pixel with \
         ground truth, depth capped to [0.001, 80] m, per-image median scaling).\n\
         Networks at {}x{}, batch {}, ResNet-18 {}, Adam {:e}, teacher and pose network \
         frozen at step {}, supervising and lookup frames {} frame(s) apart (camera speed x{}, {} \
         moving cars per 100 m, {} stops per 100 frames). \
         Training seeds {}: every figure is the mean ± standard deviation over them.\n\n",
        d.sequences,
        d.frames,
        d.width,
        d.height,
        d.seed,
        results.test_frames,
        d.test_sequences,
        r.width,
        r.height,
        r.batch_size,
        r.encoders(),
        r.learning_rate,
        r.freeze_step,
        r.frame_stride,
        d.speed_scale,
        d.moving_cars,
        d.stops,
        seeds.join(", "),
    );
    let reference = &results.reference;
    s.push_str(&format!(
        "Reference lines on the same test frames, no network: a constant depth scores abs_rel \
         {:.3}; each image row's median ground-truth depth over the training split scores \
         {:.3} (a network that has learnt the street's layout beats it). Whether the cost \
         volume can see depth errors here: {}.\n\n",
        reference.constant.abs_rel, reference.row_median.abs_rel, reference.parallax
    ));
    s
}

/// One line per run: its steps, freeze and training time.
fn runs_section(results: &ExperimentResults) -> String {
    let mut s = String::new();
    for r in &results.runs {
        let frozen = r
            .teacher_frozen_at
            .map_or("not frozen".into(), |s| format!("frozen at step {s}"));
        let stopped = r.off_track.as_ref().map_or(String::new(), |o| {
            format!("; **stopped off track at step {}**: {}", o.step, o.reason)
        });
        s.push_str(&format!(
            "- `{}` seed {}: {} steps, {frozen}, {:.0} min of training here{stopped}\n",
            r.variant.name(),
            r.seed,
            r.steps,
            r.seconds / 60.0
        ));
    }
    s
}

/// The final step's table, with the untrained networks and the reference lines.
fn final_table(results: &ExperimentResults) -> String {
    let reference = &results.reference;
    let mut s = String::new();
    let last = results.runs.iter().map(|r| r.steps).max().unwrap_or(0);
    s.push_str(&format!(
        "\n## At step {last}\n\n| model | score | abs_rel | sq_rel | rmse | a1 | moving abs_rel | static abs_rel |\n\
         |---|---|---|---|---|---|---|---|\n"
    ));
    for row in results
        .summary
        .iter()
        .filter(|r| r.step == last || r.step == 0)
    {
        if row.step == 0 && row.variant != Variant::Manydepth {
            continue;
        }
        let model = match (row.step, row.variant) {
            (0, _) => "untrained".to_string(),
            (_, Variant::Supervised) => "supervised (true depth: the ceiling)".to_string(),
            (_, Variant::GtPose) => "gt_pose (true poses: a control)".to_string(),
            (_, v) => v.name().to_string(),
        };
        s.push_str(&format!(
            "| {model} | {} | {} | {} | {} | {} | {} | {} |\n",
            row.scored.name(),
            row.abs_rel,
            row.sq_rel,
            row.rmse,
            row.a1,
            cell(row.moving_abs_rel),
            cell(row.static_abs_rel),
        ));
    }
    for (name, m) in [
        ("constant depth", &reference.constant),
        ("row medians", &reference.row_median),
    ] {
        s.push_str(&format!(
            "| {name} (no network) | - | {:.3} | {:.3} | {:.3} | {:.3} | - | - |\n",
            m.abs_rel, m.sq_rel, m.rmse, m.a1
        ));
    }
    s.push_str(
        "\nScores: multi = current and previous frame; mono = the multi-frame network with its \
         cost volume zeroed (its single-frame mode); static = the current frame as every input \
         (a camera standing still); teacher = the single-frame network trained alongside.\n",
    );
    s
}

/// The findings, each with its verdict and uncertainty.
fn findings_section(results: &ExperimentResults) -> String {
    let mut s = String::new();
    s.push_str(
        "\n## Findings\n\nEach compares paired per-seed results (the same test frames and \
         seeds); \"yes\" means the claimed side is lower by more than twice the standard error \
         of the paired difference, \"no\" that the other side is, \"no clear difference\" \
         otherwise.\n\n",
    );
    for f in &results.findings {
        let verdict = match f.verdict {
            Verdict::Yes => "yes",
            Verdict::No => "no (the opposite, beyond noise)",
            Verdict::NoClearDifference => "no clear difference",
        };
        let spread = match f.seeds {
            1 => "one seed: no standard error".to_string(),
            n => format!("± {:.4} standard error, {n} seeds", f.standard_error),
        };
        s.push_str(&format!(
            "- {}: **{verdict}** — {} {:.4} vs {} {:.4} ({}; difference {:+.4} {spread})\n",
            f.claim, f.sides[0], f.means[0], f.sides[1], f.means[1], f.metric, f.difference,
        ));
    }
    s
}

/// What the predictions looked like at each scored step, per variant, as means over seeds.
fn diagnostics_table(results: &ExperimentResults) -> String {
    let mut s = String::from(
        "\n## Diagnostics\n\nMeans over seeds at each scored step: the correlation of the pose \
         network's translation length with the true one over the test frames (and their mean \
         ratio: the network's scale), the mean predicted disparity of the images' top and \
         bottom thirds (a top nearer than the bottom is the collapse), both of the headline \
         score (multi, or the teacher of the supervised control), and the share of pixels the \
         teacher's automasking kept at the last logged training step.\n\n\
         | variant | step | translation r | translation ratio | disparity top / bottom | automask share |\n\
         |---|---|---|---|---|---|\n",
    );
    let mean = |v: Vec<f64>| Stat::of(&v).map_or("-".into(), |st| format!("{:.3}", st.mean));
    for variant in Variant::ALL {
        for step in scored_steps(&results.runs, variant) {
            let runs: Vec<&SeedRun> = results
                .runs
                .iter()
                .filter(|r| r.variant == variant)
                .collect();
            let diagnostics: Vec<_> = runs
                .iter()
                .filter_map(|r| r.score(step, variant.headline())?.diagnostics)
                .collect();
            if diagnostics.is_empty() {
                continue;
            }
            let pick = |f: fn(&Diagnostics) -> Option<f64>| {
                mean(diagnostics.iter().filter_map(f).collect())
            };
            let shares: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.curve.iter().find(|p| p.step == step)?.automask_share)
                .collect();
            s.push_str(&format!(
                "| {} | {step} | {} | {} | {} / {} | {} |\n",
                variant.name(),
                pick(|d| d.translation_correlation),
                pick(|d| d.translation_ratio),
                pick(|d| Some(d.disparity_top_third)),
                pick(|d| Some(d.disparity_bottom_third)),
                mean(shares),
            ));
        }
    }
    s
}

/// abs_rel against step for this implementation and, where given, the published one.
fn curve_table(results: &ExperimentResults) -> String {
    let of = |variant: Variant, scored: Scored, step: usize| {
        results
            .summary
            .iter()
            .find(|r| r.variant == variant && r.scored == scored && r.step == step)
            .map(|r| r.abs_rel)
    };
    let ours = |scored: Scored, step: usize| of(Variant::Manydepth, scored, step);
    let has = |variant: Variant| results.runs.iter().any(|r| r.variant == variant);
    let controls: Vec<(Variant, Scored, &str)> = [
        (
            Variant::GtPose,
            Scored::Network(Mode::Multi),
            "gt-pose multi",
        ),
        (Variant::GtPose, Scored::Teacher, "gt-pose teacher"),
        (Variant::Supervised, Scored::Teacher, "supervised"),
    ]
    .into_iter()
    .filter(|(v, _, _)| has(*v))
    .collect();
    let control_variants: Vec<Variant> = controls.iter().map(|c| c.0).collect();
    let steps = curve_steps(results, &control_variants);
    let published = |name: &str, step: usize| PublishedRun::abs_rel(&results.published, name, step);
    let paired = |other: Scored, step: usize| paired_cell(results, other, step);
    let control_heads: String = controls.iter().map(|(_, _, h)| format!(" {h} |")).collect();
    let mut s = format!(
        "\n## Learning curves (abs_rel)\n\nOurs and the published code's: mean ± standard \
         deviation over seeds. The paired columns: the per-seed difference of ours ± its \
         standard error, `*` where beyond twice it. No network: a constant depth {:.3}, the \
         training split's row medians {:.3}. The controls, where run: gt-pose (ManyDepth with \
         the true poses) and supervised (the teacher's network on the true depth).\n\n\
         | step | multi | mono | static | teacher | published multi | published zero cv | published teacher | multi - mono | multi - teacher |{control_heads}\n\
         |---|---|---|---|---|---|---|---|---|---|{}\n",
        results.reference.constant.abs_rel,
        results.reference.row_median.abs_rel,
        "---|".repeat(controls.len())
    );
    for step in steps {
        let control_cells: String = controls
            .iter()
            .map(|&(v, scored, _)| format!(" {} |", cell(of(v, scored, step))))
            .collect();
        s.push_str(&format!(
            "| {step} | {} | {} | {} | {} | {} | {} | {} | {} | {} |{control_cells}\n",
            cell(ours(Scored::Network(Mode::Multi), step)),
            cell(ours(Scored::Network(Mode::Mono), step)),
            cell(ours(Scored::Network(Mode::Static), step)),
            cell(ours(Scored::Teacher, step)),
            cell(published("multi", step)),
            cell(published("zero_cv", step)),
            cell(published("teacher", step)),
            paired(Scored::Network(Mode::Mono), step),
            paired(Scored::Teacher, step),
        ));
    }
    s
}

/// Every step scored by ManyDepth, the published runs or one of `controls`, in order.
fn curve_steps(results: &ExperimentResults, controls: &[Variant]) -> Vec<usize> {
    let mut steps: Vec<usize> = results
        .summary
        .iter()
        .filter(|r| r.variant == Variant::Manydepth || controls.contains(&r.variant))
        .map(|r| r.step)
        .collect();
    steps.extend(
        results
            .published
            .iter()
            .flat_map(|p| p.curve.iter().map(|c| c.step)),
    );
    steps.sort_unstable();
    steps.dedup();
    steps
}

/// The paired difference of multi and `other` at `step`, `*` where beyond twice its error.
fn paired_cell(results: &ExperimentResults, other: Scored, step: usize) -> String {
    multi_against(&results.runs, other, step).map_or("-".into(), |f| {
        let beyond = if f.verdict == Verdict::NoClearDifference {
            ""
        } else {
            " *"
        };
        match f.seeds {
            1 => format!("{:+.3}", f.difference),
            _ => format!("{:+.3} ± {:.3}{beyond}", f.difference, f.standard_error),
        }
    })
}
