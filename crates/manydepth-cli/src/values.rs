//! The command line's view of the libraries' names: option values parsed by the libraries' own
//! names (their `FromStr`), and the libraries' field names in errors shown as flags.

use std::str::FromStr;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use strum::VariantNames;

/// A value parser for a library enum: its names in `--help`, parsed by the library.
pub fn one_of<T>() -> impl TypedValueParser<Value = T>
where
    T: VariantNames + FromStr + Clone + Send + Sync + 'static,
    <T as FromStr>::Err: std::fmt::Display,
{
    PossibleValuesParser::new(T::VARIANTS).try_map(|s| s.parse::<T>().map_err(|e| e.to_string()))
}

/// A whole number from `lo` to `hi`: every count an option takes has a bound no real use
/// reaches, so that a typo cannot ask for all the machine's memory or time.
pub fn count(lo: u64, hi: u64) -> impl TypedValueParser<Value = usize> {
    clap::value_parser!(u64)
        .range(lo..=hi)
        .map(|v| usize::try_from(v).unwrap_or(usize::MAX))
}

/// A finite number in `lo..=hi` (`open_lo`: above `lo`, not equal to it).
pub fn number(lo: f64, hi: f64, open_lo: bool) -> impl TypedValueParser<Value = f64> {
    clap::builder::StringValueParser::new().try_map(move |s: String| {
        let v: f64 = s
            .trim()
            .parse()
            .map_err(|_| format!("'{s}' is not a number"))?;
        let above = if open_lo { v > lo } else { v >= lo };
        if v.is_finite() && above && v <= hi {
            Ok(v)
        } else {
            let open = if open_lo { "(" } else { "[" };
            Err(format!("{v} is not in {open}{lo}, {hi}]"))
        }
    })
}

/// [`number`] as an f32.
pub fn number32(lo: f64, hi: f64, open_lo: bool) -> impl TypedValueParser<Value = f32> {
    number(lo, hi, open_lo).map(|v| v as f32)
}

/// How the encoders start, as the published `--weights-init` names it.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum WeightsInit {
    /// ImageNet ResNet weights (`--imagenet-weights`, torchvision's file).
    Pretrained,
    /// Random.
    Scratch,
}

/// The flag that sets a library field (`schedule.batch_size` is `--batch-size`).
pub fn flag(field: &str) -> String {
    let renamed = [
        ("step.source_ids", "--frame-ids"),
        ("step.lookup_ids", "--num-matching-frames"),
        ("step.depth", "--min-depth/--max-depth"),
        ("step.binning", "--depth-binning"),
        ("model.resnet", "--num-layers"),
        ("model.width/model.height", "--width/--height"),
        ("model.load_weights", "--models-to-load"),
        ("scaling.factor", "--pred-depth-scale-factor"),
        ("batch", "--batch-size"),
        ("step.ssim", "--no-ssim"),
        ("step.automasking", "--disable-automasking"),
        ("step.motion_masking", "--disable-motion-masking"),
        ("step.matching_augmentation", "--no-matching-augmentation"),
        ("step.depth.min", "--min-depth"),
        ("step.depth.max", "--max-depth"),
        ("model.encoder_init", "--weights-init/--imagenet-weights"),
        ("model.load_weights.folder", "--load-weights-folder"),
        ("model.load_weights.networks", "--models-to-load"),
        ("model.mono_weights_folder", "--mono-weights-folder"),
        (
            "schedule.freeze_teacher_and_pose",
            "--freeze-teacher-and-pose",
        ),
    ];
    if let Some((_, flag)) = renamed.iter().find(|(f, _)| *f == field) {
        return flag.to_string();
    }
    let name = field.rsplit('.').next().unwrap_or(field);
    format!("--{}", name.replace('_', "-"))
}

/// An error as the command line reports it: an option's library field shown as its flag.
pub fn describe(error: &anyhow::Error) -> String {
    match error.downcast_ref::<manydepth_train::Error>() {
        Some(manydepth_train::Error::Option { option, problem }) => {
            format!("{}: {problem}", flag(option))
        }
        Some(manydepth_train::Error::ResumeChanged { state, changes }) => {
            let listed: Vec<String> = changes
                .iter()
                .map(|c| {
                    format!(
                        "{} ({}) {} (was {})",
                        flag(&c.field),
                        c.field,
                        c.given,
                        c.stored
                    )
                })
                .collect();
            format!(
                "--resume: a resumed run keeps what it computes, and these differ from the run \
                 being resumed ({}): {}; resume without them, or start a new run (another \
                 --model-name)",
                state.display(),
                listed.join(", ")
            )
        }
        _ => {
            // Errors that print their cause themselves (an I/O error after its path) would
            // otherwise show it twice.
            let mut text = error.to_string();
            for cause in error.chain().skip(1).map(|c| c.to_string()) {
                if !text.contains(&cause) {
                    text = format!("{text}: {cause}");
                }
            }
            text
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_shown_as_their_flags() {
        assert_eq!(flag("schedule.batch_size"), "--batch-size");
        assert_eq!(flag("step.source_ids"), "--frame-ids");
        assert_eq!(flag("data.frame_stride"), "--frame-stride");
        assert_eq!(flag("split"), "--split");
    }
}
