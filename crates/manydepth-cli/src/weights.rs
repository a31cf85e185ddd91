//! `manydepth weights`: the authors' models by name, and the cache that holds them; and the
//! `--model` argument of every command, which takes a folder or one of those names (fetched on
//! first use, with a progress bar).

use std::path::{Path, PathBuf};

use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use manydepth::weights::{self, fetch, ModelRef, Published, Transfer, PUBLISHED};

/// What `manydepth weights` does.
#[derive(Debug, Clone, clap::Args)]
pub struct WeightsArgs {
    #[command(subcommand)]
    pub command: WeightsCommand,
}

/// The cache's commands.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum WeightsCommand {
    /// The authors' models: name, input size, archive, and where each is in the cache.
    List,
    /// Fetch a model into the cache (again with --force, replacing a corrupt copy).
    Fetch {
        /// KITTI_MR_640_192, KITTI_HR_1024_320 or CityScapes_512_192.
        name: String,
        /// Fetch it even where it is in the cache.
        #[arg(long)]
        force: bool,
    },
    /// Print the folder a model is (or would be) in.
    Path {
        /// The model's name.
        name: String,
    },
}

/// `manydepth weights`.
pub fn run(args: &WeightsArgs) -> Result<()> {
    match &args.command {
        WeightsCommand::List => {
            println!(
                "cache: {} (${}; archives from {}, ${})",
                weights::home().display(),
                weights::HOME_VARIABLE,
                weights::base_url(),
                weights::URL_VARIABLE
            );
            for m in &PUBLISHED {
                let state = match m.cached() {
                    Some(f) => format!("cached in {} (sha256 {})", m.folder().display(), f.sha256),
                    None => "not fetched".to_string(),
                };
                println!(
                    "{:<20} {}x{}  {}  {}{}: {state}",
                    m.name,
                    m.width,
                    m.height,
                    m.trained_on,
                    m.archive,
                    if m.teacher { "" } else { " (no teacher)" },
                );
            }
            println!(
                "The weights carry the authors' licence (Niantic's non-commercial licence), not \
                 this program's."
            );
            Ok(())
        }
        WeightsCommand::Fetch { name, force } => {
            let model = Published::by_name(name)?;
            fetch_with_bar(model, *force)?;
            Ok(())
        }
        WeightsCommand::Path { name } => {
            println!("{}", Published::by_name(name)?.folder().display());
            Ok(())
        }
    }
}

/// The folder a `--model` argument names: the folder itself, or a published model's folder in
/// the cache, fetched first (with a progress bar) where it is not there yet.
pub fn model_folder(spec: &Path) -> Result<PathBuf> {
    Ok(match ModelRef::of(spec)? {
        ModelRef::Folder(dir) => dir.to_path_buf(),
        ModelRef::Published(model) => {
            if model.cached().is_none() {
                fetch_with_bar(model, false)?;
            }
            model.folder()
        }
    })
}

/// Fetches with a progress bar on stderr, then says what was fetched (with its SHA-256).
fn fetch_with_bar(model: &Published, force: bool) -> Result<()> {
    eprintln!("fetching {} from {}", model.name, model.url());
    let bar = ProgressBar::new(0).with_style(
        ProgressStyle::with_template(
            "{msg} {bar:30} {bytes}/{total_bytes}  {bytes_per_sec}  eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(model.archive);
    let result = fetch(model, force, &mut |t| match t {
        Transfer::Downloaded { bytes, total } => {
            if let Some(total) = total {
                bar.set_length(total);
            }
            bar.set_position(bytes);
        }
        Transfer::Checking => bar.set_message("checking the networks"),
    });
    bar.finish_and_clear();
    let fetched = result?;
    eprintln!(
        "{} in {} ({:.1} MB, sha256 {})",
        model.name,
        model.folder().display(),
        fetched.bytes as f64 / 1e6,
        fetched.sha256
    );
    Ok(())
}
