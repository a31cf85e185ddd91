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
        _ => format!("{error:#}"),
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
