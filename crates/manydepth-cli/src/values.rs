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
    use clap::{CommandFactory, Parser};
    use proptest::prelude::*;

    /// Every option of every command that takes a value, with the command's required options
    /// (so that the parser reaches the option under test).
    fn value_options() -> Vec<(Vec<String>, String)> {
        let mut cli = crate::Cli::command();
        cli.build();
        let mut out = vec![];
        for sub in cli.get_subcommands() {
            let mut commands = vec![(vec![sub.get_name().to_string()], sub.clone())];
            commands.extend(sub.get_subcommands().map(|s| {
                (
                    vec![sub.get_name().to_string(), s.get_name().to_string()],
                    s.clone(),
                )
            }));
            for (path, cmd) in commands {
                let required: Vec<String> = cmd
                    .get_arguments()
                    .filter(|a| a.is_required_set())
                    .filter_map(|a| a.get_long().map(|l| format!("--{l}=x")))
                    .collect();
                for arg in cmd.get_arguments() {
                    let Some(long) = arg.get_long() else { continue };
                    let takes_value = arg.get_action().takes_values();
                    if takes_value && !arg.is_required_set() {
                        let mut args = path.clone();
                        args.extend(required.iter().cloned());
                        out.push((args, format!("--{long}")));
                    }
                }
            }
        }
        out
    }

    fn value() -> impl Strategy<Value = String> {
        prop_oneof![
            Just("18446744073709551615".to_string()),
            Just("-9223372036854775808".to_string()),
            Just("-1".to_string()),
            Just("0".to_string()),
            Just("nan".to_string()),
            Just("inf".to_string()),
            Just("-inf".to_string()),
            Just("1e308".to_string()),
            Just("".to_string()),
            any::<i64>().prop_map(|v| v.to_string()),
            any::<f64>().prop_map(|v| v.to_string()),
            "[a-z0-9,x.:-]{0,12}",
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(manydepth_testkit::mutation::cases(300)))]

        /// Any value of any option is parsed or refused with a message, never a panic; training
        /// options built from an accepted one are validated without a panic either.
        #[test]
        fn any_value_of_any_option_is_parsed_or_refused(pick in any::<prop::sample::Index>(), v in value()) {
            let options = value_options();
            prop_assert!(options.len() > 60, "{} options found", options.len());
            let (args, option) = &options[pick.index(options.len())];
            let mut argv = vec!["manydepth".to_string()];
            argv.extend(args.iter().cloned());
            argv.push(format!("{option}={v}"));
            if let Ok(cli) = crate::Cli::try_parse_from(&argv) {
                if let crate::Command::Train(train) = cli.command {
                    let _ = train.flags.options();
                }
            }
        }
    }

    #[test]
    fn fields_are_shown_as_their_flags() {
        assert_eq!(flag("schedule.batch_size"), "--batch-size");
        assert_eq!(flag("step.source_ids"), "--frame-ids");
        assert_eq!(flag("data.frame_stride"), "--frame-stride");
        assert_eq!(flag("split"), "--split");
    }
}
