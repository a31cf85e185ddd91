//! Model folders: the official PyTorch layout (`encoder.pth`, `depth.pth`, ...) on load, and
//! the same names as safetensors on save, so that either loads wherever the other does.

use crate::error::ParseError;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::module::{Module, Param};
use burn::store::{
    ApplyError, ApplyResult, BurnToPyTorchAdapter, KeyRemapper, ModuleSnapshot,
    PyTorchToBurnAdapter, SafetensorsStore,
};
use burn::tensor::{Device, Tensor};

use crate::error::{CheckpointProblem, Error, Result};
#[cfg(feature = "pytorch")]
use crate::geometry::DepthRange;
use crate::model::depth_decoder::DEPTH_KEYS;
use crate::model::matching_encoder::{DepthBinning, MATCHING_KEYS};
use crate::model::resnet::{ResnetDepth, ResnetEncoder, RESNET_KEYS};
use crate::model::{mono_encoder, ManyDepth, ModelConfig, MonoDepth, PoseNet};
use crate::paths::{self, PathVisitor};
use manydepth_io::output::atomic_write;

/// How one network's official key names map onto this crate's module paths. Each rule is a
/// literal fragment pair (official, ours); a leading `^` anchors it at the start of the key.
pub(crate) type KeyRules = &'static [(&'static str, &'static str)];

/// A network file of a model folder (`encoder.pth`, ...), as `--models-to-load` names it.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    serde::Serialize,
    serde::Deserialize,
    strum::EnumString,
    strum::Display,
    strum::VariantNames,
)]
#[serde(rename_all = "snake_case")]
#[strum(serialize_all = "kebab-case")]
pub enum Network {
    /// The student's matching encoder, `encoder.pth`.
    Encoder,
    /// The student's depth decoder, `depth.pth`.
    Depth,
    /// The pose network's encoder, `pose_encoder.pth`.
    PoseEncoder,
    /// The pose decoder, `pose.pth`.
    Pose,
    /// The teacher's encoder, `mono_encoder.pth`.
    MonoEncoder,
    /// The teacher's decoder, `mono_depth.pth`.
    MonoDepth,
}

impl Network {
    /// The file name without its extension.
    pub fn stem(self) -> &'static str {
        self.file().stem
    }

    fn file(self) -> NetworkFile {
        let (stem, rules): (_, &'static [KeyRules]) = match self {
            Network::Encoder => ("encoder", &[MATCHING_KEYS, RESNET_KEYS]),
            Network::Depth => ("depth", &[DEPTH_KEYS]),
            Network::PoseEncoder => ("pose_encoder", &[RESNET_KEYS]),
            Network::Pose => ("pose", &[]),
            Network::MonoEncoder => ("mono_encoder", &[RESNET_KEYS]),
            Network::MonoDepth => ("mono_depth", &[DEPTH_KEYS]),
        };
        NetworkFile { stem, rules }
    }
}

/// A network file's name and key rules: a [`Network`]'s, or torchvision's ImageNet ResNet.
#[derive(Debug, Clone, Copy)]
struct NetworkFile {
    stem: &'static str,
    rules: &'static [KeyRules],
}

/// torchvision's ResNet keys (`conv1.weight`, `layer1.0.bn1.weight`, ...) onto a
/// `ResnetEncoder` (`encoder.` + the same).
const TORCHVISION_KEYS: KeyRules = &[("^", "^encoder.")];

/// A torchvision ImageNet ResNet file.
const IMAGENET: NetworkFile = NetworkFile {
    stem: "imagenet",
    rules: &[TORCHVISION_KEYS, RESNET_KEYS],
};

/// The rule pairs in one direction: official to ours (`load`) or back, each as (anchored,
/// from, to).
fn directed(
    rules: &[KeyRules],
    load: bool,
) -> impl Iterator<Item = (bool, &'static str, &'static str)> + '_ {
    rules
        .iter()
        .flat_map(|r| r.iter())
        .map(move |&(official, ours)| {
            let (from, to) = if load {
                (official, ours)
            } else {
                (ours, official)
            };
            (
                from.starts_with('^'),
                from.trim_start_matches('^'),
                to.trim_start_matches('^'),
            )
        })
}

/// The rules as burn-store's regex remapper takes them (the fragments are literal).
fn remapper(rules: &[KeyRules], load: bool) -> KeyRemapper {
    let escape = |s: &str| {
        s.chars().fold(String::new(), |mut out, c| {
            if !c.is_ascii_alphanumeric() && c != '_' {
                out.push('\\');
            }
            out.push(c);
            out
        })
    };
    let patterns = directed(rules, load)
        .map(|(anchored, from, to)| {
            let anchor = if anchored { "^" } else { "" };
            (format!("{anchor}{}", escape(from)), to.to_string())
        })
        .collect();
    KeyRemapper::from_patterns(patterns).expect("escaped literal fragments are valid regexes")
}

/// The file of `net` in `dir`: `.safetensors` if present, else `.pth`.
pub fn network_path(dir: &Path, net: Network) -> Option<PathBuf> {
    ["safetensors", "pth"]
        .iter()
        .map(|ext| dir.join(format!("{}.{ext}", net.stem())))
        .find(|p| p.is_file())
}

fn is_safetensors(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "safetensors")
}

/// Loads one network's weights into `module`, failing with the file and key on any tensor that
/// is missing, has the wrong shape or holds non-finite values. Entries the module has no place
/// for (torchvision's `fc`, the encoder's geometry buffers) are ignored.
pub fn load_network<M: Module>(module: M, path: &Path, net: Network) -> Result<M> {
    load_file(module, path, net.file())
}

fn load_file<M: Module>(module: M, path: &Path, net: NetworkFile) -> Result<M> {
    let mut module = module;
    let problem = |problem| Error::checkpoint(path, problem);
    let result: ApplyResult = if is_safetensors(path) {
        let mut store = SafetensorsStore::from_file(path)
            .with_from_adapter(PyTorchToBurnAdapter)
            .allow_partial(true)
            .validate(false)
            .map_indices_contiguous(false)
            .remap(remapper(net.rules, true));
        module.load_from(&mut store).map_err(|e| {
            problem(CheckpointProblem::Unreadable {
                format: "safetensors",
                detail: e.to_string(),
            })
        })?
    } else {
        load_pth(&mut module, path, net)?
    };
    if let Some(err) = result.errors.first() {
        return Err(problem(match err {
            ApplyError::ShapeMismatch {
                path: key,
                expected,
                found,
            } => CheckpointProblem::WrongShape {
                name: renamed(key, net),
                found: found.to_vec(),
                expected: expected.to_vec(),
            },
            other => CheckpointProblem::Unreadable {
                format: "checkpoint",
                detail: other.to_string(),
            },
        }));
    }
    if let Some((key, _)) = result.missing.first() {
        return Err(problem(CheckpointProblem::MissingTensor {
            name: renamed(key, net),
            count: result.missing.len(),
        }));
    }
    if let Some(key) = first_non_finite(&module) {
        return Err(problem(CheckpointProblem::NonFinite {
            name: renamed(&key, net),
        }));
    }
    Ok(module)
}

#[cfg(feature = "pytorch")]
fn load_pth<M: Module>(module: &mut M, path: &Path, net: NetworkFile) -> Result<ApplyResult> {
    let mut store = burn::store::PytorchStore::from_file(path)
        .allow_partial(true)
        .validate(false)
        .map_indices_contiguous(false)
        .remap(remapper(net.rules, true));
    module.load_from(&mut store).map_err(|e| {
        Error::checkpoint(
            path,
            CheckpointProblem::Unreadable {
                format: "PyTorch checkpoint",
                detail: e.to_string(),
            },
        )
    })
}

#[cfg(not(feature = "pytorch"))]
fn load_pth<M: Module>(_: &mut M, path: &Path, _: NetworkFile) -> Result<ApplyResult> {
    Err(Error::checkpoint(path, CheckpointProblem::PytorchDisabled))
}

/// The module path of the first parameter or running statistic with a NaN or infinity.
pub fn first_non_finite<M: Module>(module: &M) -> Option<String> {
    struct Finder(Option<String>);
    impl PathVisitor for Finder {
        fn float<const D: usize>(&mut self, path: &str, param: &Param<Tensor<D>>) {
            if self.0.is_none() && !param.val().is_finite().all().into_scalar::<bool>() {
                self.0 = Some(path.to_string());
            }
        }
    }
    paths::visit(module, Finder(None)).0
}

/// The official name of one of our module paths (for messages).
pub fn official_name(key: &str, net: Network) -> String {
    renamed(key, net.file())
}

fn renamed(key: &str, net: NetworkFile) -> String {
    let key = key.replace(".gamma", ".weight").replace(".beta", ".bias");
    directed(net.rules, false).fold(key, |k, (anchored, from, to)| match anchored {
        true => match k.strip_prefix(from) {
            Some(rest) => format!("{to}{rest}"),
            None => k,
        },
        false => k.replacen(from, to, 1),
    })
}

/// Saves one network as `<stem>.safetensors` under the official key names, atomically.
fn save_network<M: Module>(
    module: &M,
    dir: &Path,
    net: Network,
    metadata: &[(&str, String)],
) -> Result<PathBuf> {
    let net = net.file();
    let path = dir.join(format!("{}.safetensors", net.stem));
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(BurnToPyTorchAdapter)
        .remap(remapper(net.rules, false));
    for (k, v) in metadata {
        store = store.metadata(*k, v.clone());
    }
    let unwritable = |e: String| {
        Error::checkpoint(
            &path,
            CheckpointProblem::Unreadable {
                format: "safetensors",
                detail: format!("cannot serialise: {e}"),
            },
        )
    };
    module
        .save_into(&mut store)
        .map_err(|e| unwritable(e.to_string()))?;
    let bytes = store.get_bytes().map_err(|e| unwritable(e.to_string()))?;
    atomic_write(&path, &bytes)?;
    Ok(path)
}

/// Metadata key of the full model configuration in our `encoder.safetensors`.
const CONFIG_KEY: &str = "manydepth_config";

/// A safetensors header is 8 bytes of length, then that much JSON; longer than this is not one.
const MAX_SAFETENSORS_HEADER: u64 = 100 << 20;

/// Reads the `__metadata__` map of a safetensors header (`bytes` starts with the file's
/// first bytes; the header must lie within them).
fn safetensors_metadata(bytes: &[u8]) -> Result<HashMap<String, String>, ParseError> {
    let len = bytes
        .get(..8)
        .ok_or("not a safetensors file (shorter than its length field)")?;
    let len = u64::from_le_bytes(len.try_into().expect("eight bytes"));
    if len > MAX_SAFETENSORS_HEADER {
        return Err(format!("not a safetensors file (header of {len} bytes)").into());
    }
    let header = bytes
        .get(8..8 + len as usize)
        .ok_or("truncated safetensors header")?;
    let header: serde_json::Value = serde_json::from_slice(header)
        .map_err(|e| format!("not a safetensors file (bad header: {e})"))?;
    Ok(header
        .get("__metadata__")
        .and_then(|m| serde_json::from_value(m.clone()).ok())
        .unwrap_or_default())
}

/// The header part of a safetensors file.
fn read_safetensors_header(path: &Path) -> Result<Vec<u8>> {
    use std::io::Read;
    let io = |e| Error::io(path, e);
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut len = [0u8; 8];
    let mut head = vec![];
    if f.read_exact(&mut len).is_ok() {
        head.extend_from_slice(&len);
        let n = u64::from_le_bytes(len).min(MAX_SAFETENSORS_HEADER + 1);
        f.take(n).read_to_end(&mut head).map_err(io)?;
    }
    Ok(head)
}

/// Works out the model configuration of a folder from its encoder file.
pub fn read_config(dir: &Path, binning: Option<DepthBinning>) -> Result<ModelConfig> {
    let path = network_path(dir, Network::Encoder).ok_or_else(|| {
        Error::checkpoint(
            dir,
            CheckpointProblem::MissingNetwork {
                stem: Network::Encoder.stem(),
            },
        )
    })?;
    let metadata = |m: String| Error::checkpoint(&path, CheckpointProblem::Metadata(m));
    let config = if is_safetensors(&path) {
        let meta = safetensors_metadata(&read_safetensors_header(&path)?).map_err(|e| {
            Error::checkpoint(
                &path,
                CheckpointProblem::Unreadable {
                    format: "safetensors",
                    detail: e.to_string(),
                },
            )
        })?;
        let json = meta
            .get(CONFIG_KEY)
            .ok_or_else(|| metadata(format!("no '{CONFIG_KEY}' metadata")))?;
        let mut config: ModelConfig = serde_json::from_str(json)
            .map_err(|e| metadata(format!("bad '{CONFIG_KEY}' metadata: {e}")))?;
        if let Some(b) = binning {
            config.binning = b;
        }
        config
    } else {
        pth_config(&path, binning)?
    };
    config.validate().map_err(|e| metadata(e.to_string()))?;
    Ok(config)
}

/// The configuration of an official `encoder.pth`: its extra entries and the shapes of its
/// tensors.
#[cfg(feature = "pytorch")]
fn pth_config(path: &Path, binning: Option<DepthBinning>) -> Result<ModelConfig> {
    use burn::store::pytorch_reader::PytorchReader;

    /// The extra entries the published trainer stores in `encoder.pth`.
    #[derive(Debug, serde::Deserialize)]
    struct EncoderMeta {
        height: usize,
        width: usize,
        min_depth_bin: f64,
        max_depth_bin: f64,
    }

    let metadata = |m: String| Error::checkpoint(path, CheckpointProblem::Metadata(m));
    let meta: EncoderMeta = PytorchReader::load_config(path, None).map_err(|e| {
        metadata(format!(
            "not a ManyDepth encoder checkpoint (height/width/min_depth_bin/max_depth_bin): {e}"
        ))
    })?;
    let reader = PytorchReader::new(path).map_err(|e| {
        Error::checkpoint(
            path,
            CheckpointProblem::Unreadable {
                format: "PyTorch checkpoint",
                detail: e.to_string(),
            },
        )
    })?;
    let has = |k: &str| reader.get(k).is_some();
    let count = |stage: &str| {
        (0..64)
            .take_while(|i| has(&format!("{stage}.{i}.conv1.weight")))
            .count()
    };
    let resnet = match (has("layer1.1.0.conv3.weight"), count("layer3")) {
        (false, 2) => ResnetDepth::R18,
        (false, 6) => ResnetDepth::R34,
        (true, 6) => ResnetDepth::R50,
        (true, 23) => ResnetDepth::R101,
        (true, 36) => ResnetDepth::R152,
        (_, n) => {
            return Err(metadata(format!(
                "unrecognised ResNet ({n} blocks in layer3)"
            )))
        }
    };
    let reduce = reader.get("reduce_conv.0.weight").ok_or_else(|| {
        Error::checkpoint(
            path,
            CheckpointProblem::MissingTensor {
                name: "reduce_conv.0.weight".into(),
                count: 1,
            },
        )
    })?;
    let bins = reduce
        .shape()
        .get(1)
        .and_then(|c| c.checked_sub(resnet.channels()[1]))
        .filter(|&b| b > 0)
        .ok_or_else(|| metadata("'reduce_conv.0.weight' has an unexpected shape".into()))?;
    Ok(ModelConfig {
        resnet,
        height: meta.height,
        width: meta.width,
        num_depth_bins: bins,
        binning: binning.unwrap_or(DepthBinning::Linear),
        bins: DepthRange {
            min: meta.min_depth_bin,
            max: meta.max_depth_bin,
        },
    })
}

#[cfg(not(feature = "pytorch"))]
fn pth_config(path: &Path, _: Option<DepthBinning>) -> Result<ModelConfig> {
    Err(Error::checkpoint(path, CheckpointProblem::PytorchDisabled))
}

/// Whether a network of a model folder is loaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Need {
    /// It must be there.
    Required,
    /// Load it if its files are there.
    IfPresent,
    /// Leave it out.
    Skip,
}

/// How to load a model folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadOptions {
    /// Whether to load the single-frame teacher (`mono_encoder`, `mono_depth`).
    pub teacher: Need,
    /// Whether to load the pose network (mono mode needs none).
    pub pose: Need,
    /// Override the depth-bin spacing (official `.pth` files do not record it; linear
    /// otherwise).
    pub binning: Option<DepthBinning>,
}

impl Default for LoadOptions {
    /// What inference needs: the multi-frame and pose networks, no teacher.
    fn default() -> Self {
        LoadOptions {
            teacher: Need::Skip,
            pose: Need::Required,
            binning: None,
        }
    }
}

/// Loads a model folder (official `.pth` files or our `.safetensors`).
pub fn load_model(dir: &Path, options: LoadOptions, device: &Device) -> Result<ManyDepth> {
    let folder = crate::weights::resolve(dir)?;
    // A published model's cached folder that does not load is fetched again, not mended.
    load_folder(&folder, options, device).map_err(|e| match crate::weights::cached_at(&folder) {
        Some(model) => Error::CachedModel {
            name: model.name,
            source: Box::new(e),
        },
        None => e,
    })
}

fn load_folder(dir: &Path, options: LoadOptions, device: &Device) -> Result<ManyDepth> {
    if !dir.is_dir() {
        return Err(Error::checkpoint(dir, CheckpointProblem::FolderNotFound));
    }
    let config = read_config(dir, options.binning)?;
    let require = |net: Network| {
        network_path(dir, net).ok_or_else(|| {
            Error::checkpoint(dir, CheckpointProblem::MissingNetwork { stem: net.stem() })
        })
    };
    let fresh = ManyDepth::new(config, false, device);
    let encoder = load_network(fresh.encoder, &require(Network::Encoder)?, Network::Encoder)?;
    let depth = load_network(fresh.depth, &require(Network::Depth)?, Network::Depth)?;
    let has_pose = network_path(dir, Network::PoseEncoder).is_some()
        && network_path(dir, Network::Pose).is_some();
    let pose = match (options.pose, fresh.pose) {
        (Need::Skip, _) | (_, None) => None,
        (Need::IfPresent, _) if !has_pose => None,
        (_, Some(fresh)) => Some(PoseNet {
            encoder: load_network(
                fresh.encoder,
                &require(Network::PoseEncoder)?,
                Network::PoseEncoder,
            )?,
            decoder: load_network(fresh.decoder, &require(Network::Pose)?, Network::Pose)?,
        }),
    };
    let present = network_path(dir, Network::MonoEncoder).is_some()
        && network_path(dir, Network::MonoDepth).is_some();
    let mono = match options.teacher {
        Need::Skip => None,
        Need::IfPresent if !present => None,
        _ => {
            let m = MonoDepth::new(config.resnet, device);
            Some(MonoDepth {
                encoder: load_network(
                    m.encoder,
                    &require(Network::MonoEncoder)?,
                    Network::MonoEncoder,
                )?,
                decoder: load_network(
                    m.decoder,
                    &require(Network::MonoDepth)?,
                    Network::MonoDepth,
                )?,
            })
        }
    };
    Ok(ManyDepth {
        config,
        encoder,
        depth,
        pose,
        mono,
        device: device.clone(),
    })
}

/// Saves every network of `model` into `dir` as safetensors under the official names; the
/// encoder carries the resolution and depth-bin range like the published `encoder.pth`.
fn save_model(model: &ManyDepth, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let c = &model.config;
    let config = serde_json::to_string(c).expect("a model configuration serialises");
    let meta = [
        (CONFIG_KEY, config),
        ("height", c.height.to_string()),
        ("width", c.width.to_string()),
        ("min_depth_bin", c.bins.min.to_string()),
        ("max_depth_bin", c.bins.max.to_string()),
    ];
    save_network(&model.encoder, dir, Network::Encoder, &meta)?;
    save_network(&model.depth, dir, Network::Depth, &[])?;
    if let Some(pose) = &model.pose {
        save_network(&pose.encoder, dir, Network::PoseEncoder, &[])?;
        save_network(&pose.decoder, dir, Network::Pose, &[])?;
    }
    if let Some(m) = &model.mono {
        save_network(&m.encoder, dir, Network::MonoEncoder, &[])?;
        save_network(&m.decoder, dir, Network::MonoDepth, &[])?;
    }
    Ok(())
}

/// Loads torchvision's ImageNet checkpoint (e.g. `resnet18-f37072fd.pth`, or the same keys as
/// safetensors) into a fresh encoder of `images` RGB images stacked on channels; its `fc` is
/// ignored. For more than one image (the pose encoder's two) conv1's RGB kernels are repeated
/// for each image and divided by their count, as the published code initialises them, so that
/// the same image stacked gives ImageNet's response.
pub fn load_imagenet(
    path: &Path,
    depth: ResnetDepth,
    images: usize,
    device: &Device,
) -> Result<ResnetEncoder> {
    if !path.is_file() {
        return Err(Error::checkpoint(
            path,
            CheckpointProblem::Unreadable {
                format: "ImageNet weights",
                detail: "not found (torchvision publishes resnet18-f37072fd.pth and friends)"
                    .into(),
            },
        ));
    }
    let mut encoder = load_file(mono_encoder(depth, 1, device), path, IMAGENET)?;
    if images > 1 {
        let conv1 = &mut encoder.encoder.conv1;
        conv1.weight = conv1
            .weight
            .clone()
            .map(|w| Tensor::cat(vec![w; images], 1).div_scalar(images as f64));
    }
    Ok(encoder)
}

impl ManyDepth {
    /// Loads a model folder for prediction (without the teacher), official `.pth` files or
    /// this crate's `.safetensors`.
    pub fn load(dir: impl AsRef<Path>, device: &Device) -> Result<ManyDepth> {
        load_model(dir.as_ref(), LoadOptions::default(), device)
    }

    /// Saves the model as a folder that [`ManyDepth::load`] and the published code's layout
    /// agree on.
    pub fn save(&self, dir: impl AsRef<Path>) -> Result<()> {
        save_model(self, dir.as_ref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_names_undo_the_key_rules() {
        assert_eq!(
            official_name("layer0.conv.weight", Network::Encoder),
            "layer0.0.weight"
        );
        assert_eq!(
            official_name("layer1.0.downsample.bn.gamma", Network::Encoder),
            "layer1.1.0.downsample.1.weight"
        );
        assert_eq!(
            official_name("dispconv.2.conv.bias", Network::Depth),
            "decoder.12.conv.bias"
        );
        assert_eq!(renamed("encoder.conv1.weight", IMAGENET), "conv1.weight");
    }

    #[test]
    fn safetensors_headers_are_checked() {
        assert!(safetensors_metadata(b"short").is_err());
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend_from_slice(b"{}");
        assert!(safetensors_metadata(&huge).is_err());
        let json = br#"{"__metadata__":{"a":"b"}}"#;
        let mut ok = (json.len() as u64).to_le_bytes().to_vec();
        ok.extend_from_slice(json);
        assert_eq!(safetensors_metadata(&ok).unwrap()["a"], "b");
        assert!(safetensors_metadata(&ok[..ok.len() - 1]).is_err());
    }
}
