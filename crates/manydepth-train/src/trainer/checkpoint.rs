//! A run's checkpoints: `weights_N/` holds the networks under the official names (loadable by
//! `infer`, `eval` and `--load-weights-folder`), `train_state.json`, and `resume/` (the networks
//! with their parameter ids and the optimiser's moments), written under a temporary name and
//! renamed, so that a killed run leaves only complete checkpoints.

use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use burn::store::{BurnpackStore, ModuleSnapshot};
use manydepth::geometry::DepthRange;
use manydepth::ModelConfig;
use manydepth_io::output::atomic_write;

use super::options::TrainOptions;
use crate::error::{Error, IoContext, Result};
use crate::step::TrainModels;

/// What a run remembers between checkpoints.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct TrainState {
    /// The epoch under way (or, with `epoch_done`, just finished).
    pub epoch: usize,
    /// Steps taken so far.
    pub step: usize,
    /// The step at which `epoch` began.
    pub epoch_start_step: usize,
    /// Whether `epoch` ran to its end; a run stopped by `--max-steps` resumes mid-epoch.
    pub epoch_done: bool,
    /// The cost volume's learned range.
    pub trackers: DepthRange,
    /// Whether the teacher and pose network are frozen.
    pub teacher_frozen: bool,
    /// The step at which they froze.
    pub teacher_frozen_at: Option<usize>,
    /// The epoch the learning-rate schedule counts from (the freeze restarts it).
    pub lr_base_epoch: usize,
    /// The options the run was last saved with (none in checkpoints written before the options
    /// took their present form: a resume from one cannot check them).
    #[serde(default, deserialize_with = "options_if_readable")]
    pub options: Option<TrainOptions>,
}

/// The stored options where they are of the present layout; none otherwise.
fn options_if_readable<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<TrainOptions>, D::Error> {
    let value = <serde_json::Value as serde::Deserialize>::deserialize(d)?;
    Ok(serde_json::from_value(value).ok())
}

impl TrainState {
    /// The state of a run about to start.
    pub fn fresh(options: &TrainOptions) -> Self {
        TrainState {
            epoch: 0,
            step: 0,
            epoch_start_step: 0,
            epoch_done: false,
            trackers: DepthRange::INITIAL_BINS,
            teacher_frozen: options.schedule.freeze_teacher_and_pose,
            teacher_frozen_at: options.schedule.freeze_teacher_and_pose.then_some(0),
            lr_base_epoch: 0,
            options: Some(options.clone()),
        }
    }

    /// The state a resumed run starts from: the next epoch after a finished one, else the
    /// same epoch where it stopped.
    pub fn continued(mut self) -> Self {
        if self.epoch_done {
            self.epoch += 1;
            self.epoch_start_step = self.step;
            self.epoch_done = false;
        }
        self
    }

    /// Reads `train_state.json` of a checkpoint.
    pub fn read(checkpoint: &Path) -> Result<Self> {
        let path = checkpoint.join(STATE_FILE);
        let text = std::fs::read_to_string(&path).at(&path)?;
        serde_json::from_str(&text).map_err(|e| Error::file(&path, format!("bad train state: {e}")))
    }
}

/// The state's file in a checkpoint.
pub const STATE_FILE: &str = "train_state.json";
const RESUME_MODELS: &str = "resume/train_models.bpk";
const RESUME_OPTIMIZER: &str = "resume/optimizer.bpk";

/// The complete `weights_N` folders of a run, oldest first.
pub fn checkpoints(models_dir: &Path) -> Vec<(usize, PathBuf)> {
    let Ok(entries) = std::fs::read_dir(models_dir) else {
        return vec![];
    };
    let mut found: Vec<(usize, PathBuf)> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n: usize = e
                .file_name()
                .to_str()?
                .strip_prefix("weights_")?
                .parse()
                .ok()?;
            e.path().join(STATE_FILE).is_file().then(|| (n, e.path()))
        })
        .collect();
    found.sort();
    found
}

/// The newest complete `weights_N` folder of a run, if any.
pub fn last_checkpoint(models_dir: &Path) -> Option<(usize, PathBuf)> {
    checkpoints(models_dir).pop()
}

/// The half-written checkpoint folders a killed save left (`.weights_N.partial<pid>`).
pub fn partial_checkpoints(models_dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(models_dir) else {
        return vec![];
    };
    entries
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with(".weights_") && n.contains(".partial"))
        })
        .collect()
}

/// Removes all but the newest `keep` checkpoints of a run.
pub fn prune_checkpoints(models_dir: &Path, keep: usize) -> Result<()> {
    let all = checkpoints(models_dir);
    for (_, dir) in &all[..all.len().saturating_sub(keep)] {
        std::fs::remove_dir_all(dir).at(dir)?;
    }
    Ok(())
}

/// Writes a model folder atomically: into a temporary sibling, renamed into place.
pub fn save_folder_atomically(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.with_file_name(format!(".{name}.partial{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    if let Err(e) = fill(&tmp) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    let _ = std::fs::remove_dir_all(dir);
    std::fs::rename(&tmp, dir).at(dir)
}

/// Saves `weights_{epoch}`: the inference model (the pose decoder with the step's translation
/// scale folded in), the exact training state and the optimiser.
pub fn save_checkpoint(
    models: &TrainModels,
    config: ModelConfig,
    pose_translation_scale: f64,
    optim: &ModuleOptimizer,
    state: &TrainState,
    models_dir: &Path,
) -> Result<PathBuf> {
    let dir = models_dir.join(format!("weights_{}", state.epoch));
    save_folder_atomically(&dir, |tmp| {
        models.to_model(config, pose_translation_scale)?.save(tmp)?;
        std::fs::create_dir_all(tmp.join("resume")).at(tmp)?;
        let mut store = BurnpackStore::from_file(tmp.join(RESUME_MODELS));
        models
            .save_into(&mut store)
            .map_err(|e| Error::file(tmp.join(RESUME_MODELS), format!("cannot save: {e}")))?;
        optim
            .save(tmp.join(RESUME_OPTIMIZER))
            .map_err(|e| Error::file(tmp.join(RESUME_OPTIMIZER), format!("cannot save: {e:?}")))?;
        let json = serde_json::to_string_pretty(state).expect("a train state serialises");
        atomic_write(&tmp.join(STATE_FILE), json.as_bytes())?;
        Ok(())
    })?;
    Ok(dir)
}

/// Restores the networks (with their parameter ids) and the optimiser of a checkpoint.
pub fn restore(
    models: TrainModels,
    optim: ModuleOptimizer,
    checkpoint: &Path,
) -> Result<(TrainModels, ModuleOptimizer)> {
    let mut models = models;
    let path = checkpoint.join(RESUME_MODELS);
    let mut store = BurnpackStore::from_file(&path);
    models
        .load_from(&mut store)
        .map_err(|e| Error::file(&path, format!("unreadable training state: {e}")))?;
    let path = checkpoint.join(RESUME_OPTIMIZER);
    let optim = optim
        .load(&path)
        .map_err(|e| Error::file(&path, format!("unreadable optimiser state: {e:?}")))?;
    Ok((models, optim))
}
