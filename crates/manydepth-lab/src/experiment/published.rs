//! The published code's learning curves on the same data, from the logs of
//! `../shared/bench/published_synth.py` (one `seedN.log` per seed), refused where their recipe
//! is not the experiment's.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};

use manydepth_cli::values::WeightsInit;
use manydepth_train::step::ConsistencyQuantity;

use super::report::Stat;
use super::Recipe;

/// One evaluation of the published code: `[abs_rel, sq_rel, rmse, a1]` by score name
/// (`multi`, `zero_cv`, `teacher`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PublishedPoint {
    /// Training steps taken.
    pub step: usize,
    /// The metrics by score.
    pub scores: BTreeMap<String, [f64; 4]>,
}

/// The learning rate of `published_synth.py` logs whose header does not print it (the
/// script's versions before `LR` and `STRIDE`).
const LEARNING_RATE: f64 = 1e-4;

/// The line a run's log may start with to record the script's `WARMUP` and `CLIP` settings,
/// which its own header does not print: `published options: warmup N, clip X` (0: off).
const OPTIONS_LINE: &str = "published options: ";

/// The warm-up and clipping a log records (none where it has no options line).
fn parse_options(text: &str) -> (Option<usize>, Option<f64>) {
    let Some(line) = text.lines().find_map(|l| l.strip_prefix(OPTIONS_LINE)) else {
        return (None, None);
    };
    let value = |key: &str| {
        line.split(", ")
            .find_map(|f| f.strip_prefix(key))
            .and_then(|v| v.trim().parse::<f64>().ok())
            .filter(|v| *v > 0.0)
    };
    (value("warmup ").map(|v| v as usize), value("clip "))
}

/// Reads the recipe from a log's first line, `published code on ROOT: N train, M test, WxH bB,
/// S steps, freeze at F, seed S[, stride N, lr R]`; the script always starts from scratch.
/// Warm-up and clipping are read from the options line; the gt-pose scale does not apply.
fn parse_recipe(header: &str) -> Option<Recipe> {
    let rest = header.strip_prefix("published code on ")?;
    let fields: Vec<&str> = rest.rsplit_once(": ")?.1.split(", ").collect();
    let (size, freeze, stride, learning_rate) = match fields[..] {
        [_, _, size, _, freeze, _] => (size, freeze, 1, LEARNING_RATE),
        [_, _, size, _, freeze, _, stride, lr] => (
            size,
            freeze,
            stride.strip_prefix("stride ")?.parse().ok()?,
            lr.strip_prefix("lr ")?.parse().ok()?,
        ),
        _ => return None,
    };
    let (dims, batch) = size.split_once(" b")?;
    let (width, height) = dims.split_once('x')?;
    Some(Recipe {
        width: width.parse().ok()?,
        height: height.parse().ok()?,
        batch_size: batch.parse().ok()?,
        freeze_step: freeze.strip_prefix("freeze at ")?.parse().ok()?,
        learning_rate,
        encoder_init: WeightsInit::Scratch,
        frame_stride: stride,
        lr_warmup_steps: None,
        clip_grad_norm: None,
        v1_multiscale: false,
        pose_warmup_steps: None,
        pose_lr_scale: None,
        pose_translation_scale: None,
        gt_pose_scale: 0.0,
        consistency_on: ConsistencyQuantity::Depth,
    })
}

/// One seed's run of the published code.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PublishedRun {
    /// The log it came from (its file name in `--published-logs`).
    pub log: String,
    /// What it was trained with.
    pub recipe: Recipe,
    /// Its evaluations in step order.
    pub curve: Vec<PublishedPoint>,
}

impl PublishedRun {
    /// The mean and spread of abs_rel of score `name` at `step` over the runs that have it.
    pub fn abs_rel(runs: &[PublishedRun], name: &str, step: usize) -> Option<Stat> {
        let values: Vec<f64> = runs
            .iter()
            .filter_map(|r| r.curve.iter().find(|p| p.step == step))
            .filter_map(|p| p.scores.get(name).map(|m| m[0]))
            .collect();
        Stat::of(&values)
    }
}

/// Parses a log's evaluation lines: `step N ...: {'multi': [a, b, c, d], ...}`.
pub fn parse_log(text: &str) -> Vec<PublishedPoint> {
    text.lines()
        .filter_map(|line| {
            let rest = line.strip_prefix("step ")?;
            let step = rest.split_whitespace().next()?.parse().ok()?;
            let dict = &line[line.find('{')?..];
            let scores = serde_json::from_str(&dict.replace('\'', "\"")).ok()?;
            Some(PublishedPoint { step, scores })
        })
        .collect()
}

/// Every `*.log` of a folder, in name order; an error where one was trained otherwise than
/// `expected` (its curves would not be comparable).
pub fn read_logs(dir: &Path, expected: &Recipe) -> Result<Vec<PublishedRun>> {
    let mut logs: Vec<_> = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot list the published logs", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "log"))
        .collect();
    logs.sort();
    let runs: Vec<PublishedRun> = logs
        .iter()
        .map(|path| {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("{}: unreadable", path.display()))?;
            let mut recipe = text.lines().find_map(parse_recipe).with_context(|| {
                format!(
                    "{}: no `published code on ...` line giving the recipe",
                    path.display()
                )
            })?;
            (recipe.lr_warmup_steps, recipe.clip_grad_norm) = parse_options(&text);
            recipe.gt_pose_scale = expected.gt_pose_scale;
            if recipe != *expected {
                anyhow::bail!(
                    "{}: trained with {recipe}, this experiment with {expected}: the curves \
                     would not be comparable (run published_synth.py with this recipe)",
                    path.display()
                );
            }
            Ok(PublishedRun {
                log: path
                    .file_name()
                    .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
                recipe,
                curve: parse_log(&text),
            })
        })
        .collect::<Result<_>>()?;
    if runs.iter().all(|r| r.curve.is_empty()) {
        anyhow::bail!("{}: no evaluation lines in the logs", dir.display());
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evaluation_lines_parse() {
        let log = "published code on x: 990 train\n\
            step 0 [abs_rel, sq_rel, rmse, a1]: {'multi': [0.6964, 10.37, 17.39, 0.2634], 'zero_cv': [0.6964, 10.37, 17.39, 0.2634], 'teacher': [0.69, 10.3, 17.37, 0.26]}\n\
            step 50 loss 0.31 bins 0.1-3.0 (2.5 s/step): {'multi': [0.65, 9.1, 16.0, 0.3], 'zero_cv': [0.66, 9.2, 16.1, 0.29], 'teacher': [0.7, 10.0, 17.0, 0.27]}\n\
            step 3: teacher and pose frozen; bins 0.1-3.0\n";
        let curve = parse_log(log);
        assert_eq!(curve.len(), 2);
        assert_eq!(curve[1].step, 50);
        assert_eq!(curve[1].scores["zero_cv"][0], 0.66);
    }

    const HEADER: &str =
        "published code on /tmp/a: b/data: 990 train, 60 test, 192x64 b4, 300 steps, freeze at 450, seed 1";

    #[test]
    fn the_header_gives_the_recipe() {
        let recipe = parse_recipe(HEADER).unwrap();
        assert_eq!(
            recipe,
            Recipe {
                width: 192,
                height: 64,
                batch_size: 4,
                freeze_step: 450,
                learning_rate: LEARNING_RATE,
                encoder_init: WeightsInit::Scratch,
                frame_stride: 1,
                lr_warmup_steps: None,
                clip_grad_norm: None,
                v1_multiscale: false,
                pose_warmup_steps: None,
                pose_lr_scale: None,
                pose_translation_scale: None,
                gt_pose_scale: 0.0,
                consistency_on: ConsistencyQuantity::Depth,
            }
        );
        assert_eq!(parse_recipe("published code on x: 990 train"), None);
        let now = parse_recipe(&format!("{HEADER}, stride 3, lr 3e-05")).unwrap();
        assert_eq!((now.frame_stride, now.learning_rate), (3, 3e-5));
    }

    #[test]
    fn logs_of_another_recipe_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let log = dir.path().join("seed1.log");
        std::fs::write(
            &log,
            format!("{HEADER}\nstep 0 [abs_rel, sq_rel, rmse, a1]: {{'multi': [0.7, 10.0, 17.0, 0.26]}}\n"),
        )
        .unwrap();
        let same = parse_recipe(HEADER).unwrap();
        assert_eq!(read_logs(dir.path(), &same).unwrap()[0].curve.len(), 1);
        let other = Recipe {
            learning_rate: 3e-5,
            ..same
        };
        let err = format!("{:#}", read_logs(dir.path(), &other).unwrap_err());
        assert!(
            err.contains("seed1.log") && err.contains("Adam 1e-4"),
            "{err}"
        );
        std::fs::write(&log, "step 0 [abs_rel]: {'multi': [0.7, 1.0, 1.0, 0.2]}\n").unwrap();
        let err = format!("{:#}", read_logs(dir.path(), &same).unwrap_err());
        assert!(err.contains("no `published code on"), "{err}");
    }
}
