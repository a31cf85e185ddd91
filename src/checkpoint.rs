//! Model folders: the official PyTorch layout (`encoder.pth`, `depth.pth`, ...) on load, and
//! the same names as safetensors on save, so that either loads wherever the other does.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use burn::module::Module;
use burn::store::pytorch_reader::PytorchReader;
use burn::store::{
    ApplyError, ApplyResult, BurnToPyTorchAdapter, KeyRemapper, ModuleSnapshot,
    PyTorchToBurnAdapter, PytorchStore, SafetensorsStore,
};
use burn::tensor::Device;

use crate::model::depth_decoder::DEPTH_KEYS;
use crate::model::matching_encoder::{DepthBinning, MATCHING_KEYS};
use crate::model::resnet::{ResnetDepth, RESNET_KEYS};
use crate::model::{ManyDepth, ModelConfig, MonoDepth, PoseNet};
use crate::util::atomic_write;

/// How one network's official key names map onto this crate's module paths. Each rule is a
/// literal fragment pair (official, ours); a leading `^` anchors it at the start of the key.
pub type KeyRules = &'static [(&'static str, &'static str)];

/// One network file of a model folder.
#[derive(Debug, Clone, Copy)]
pub struct NetworkFile {
    pub stem: &'static str,
    pub rules: &'static [KeyRules],
}

pub const ENCODER: NetworkFile = NetworkFile {
    stem: "encoder",
    rules: &[MATCHING_KEYS, RESNET_KEYS],
};
pub const DEPTH: NetworkFile = NetworkFile {
    stem: "depth",
    rules: &[DEPTH_KEYS],
};
pub const POSE_ENCODER: NetworkFile = NetworkFile {
    stem: "pose_encoder",
    rules: &[RESNET_KEYS],
};
pub const POSE: NetworkFile = NetworkFile {
    stem: "pose",
    rules: &[],
};
pub const MONO_ENCODER: NetworkFile = NetworkFile {
    stem: "mono_encoder",
    rules: &[RESNET_KEYS],
};
pub const MONO_DEPTH: NetworkFile = NetworkFile {
    stem: "mono_depth",
    rules: &[DEPTH_KEYS],
};

/// Regex rewrites in one direction: official to ours (`load`) or back.
fn rewrites(rules: &[KeyRules], load: bool) -> Vec<(String, String)> {
    rules
        .iter()
        .flat_map(|r| r.iter())
        .map(|&(official, ours)| {
            let (from, to) = if load {
                (official, ours)
            } else {
                (ours, official)
            };
            let anchored = from.starts_with('^');
            let from = from.trim_start_matches('^');
            let to = to.trim_start_matches('^');
            let prefix = if anchored { "^" } else { "" };
            (format!("{prefix}{}", regex::escape(from)), to.to_string())
        })
        .collect()
}

/// The file of `net` in `dir`: `.safetensors` if present, else `.pth`.
pub fn network_path(dir: &Path, net: NetworkFile) -> Option<PathBuf> {
    ["safetensors", "pth"]
        .iter()
        .map(|ext| dir.join(format!("{}.{ext}", net.stem)))
        .find(|p| p.is_file())
}

fn is_safetensors(path: &Path) -> bool {
    path.extension().is_some_and(|e| e == "safetensors")
}

/// Loads one network's weights into `module`, failing with the file and key on any tensor that
/// is missing or has the wrong shape. Entries the module has no place for (torchvision's `fc`,
/// the encoder's geometry buffers) are ignored.
pub fn load_network<M: Module>(module: M, path: &Path, net: NetworkFile) -> Result<M> {
    let mut module = module;
    let remapper =
        KeyRemapper::from_patterns(rewrites(net.rules, true)).expect("key rules are valid regexes");
    let result: ApplyResult = if is_safetensors(path) {
        let mut store = SafetensorsStore::from_file(path)
            .with_from_adapter(PyTorchToBurnAdapter)
            .allow_partial(true)
            .validate(false)
            .map_indices_contiguous(false)
            .remap(remapper);
        module.load_from(&mut store).map_err(|e| {
            anyhow::anyhow!("{}: not a readable safetensors file: {e}", path.display())
        })?
    } else {
        let mut store = PytorchStore::from_file(path)
            .allow_partial(true)
            .validate(false)
            .map_indices_contiguous(false)
            .remap(remapper);
        module.load_from(&mut store).map_err(|e| {
            anyhow::anyhow!("{}: not a readable PyTorch checkpoint: {e}", path.display())
        })?
    };
    if let Some(err) = result.errors.first() {
        let msg = match err {
            ApplyError::ShapeMismatch {
                path: key,
                expected,
                found,
            } => format!(
                "tensor '{}' has shape {:?}, expected {:?}",
                official_name(key, net),
                found.to_vec(),
                expected.to_vec()
            ),
            other => other.to_string(),
        };
        bail!("{}: {msg}", path.display());
    }
    if let Some((key, _)) = result.missing.first() {
        bail!(
            "{}: missing tensor '{}' ({} missing in all)",
            path.display(),
            official_name(key, net),
            result.missing.len()
        );
    }
    Ok(module)
}

/// The official name of one of our module paths (for messages).
pub fn official_name(key: &str, net: NetworkFile) -> String {
    let key = key.replace(".gamma", ".weight").replace(".beta", ".bias");
    rewrites(net.rules, false)
        .iter()
        .fold(key, |k, (from, to)| {
            regex::Regex::new(from)
                .map(|re| re.replace(&k, to.as_str()).into_owned())
                .unwrap_or(k)
        })
}

/// Saves one network as `<stem>.safetensors` under the official key names, atomically.
pub fn save_network<M: Module>(
    module: &M,
    dir: &Path,
    net: NetworkFile,
    metadata: &[(&str, String)],
) -> Result<PathBuf> {
    let remapper = KeyRemapper::from_patterns(rewrites(net.rules, false))
        .expect("key rules are valid regexes");
    let mut store = SafetensorsStore::from_bytes(None)
        .with_to_adapter(BurnToPyTorchAdapter)
        .remap(remapper);
    for (k, v) in metadata {
        store = store.metadata(*k, v.clone());
    }
    module
        .save_into(&mut store)
        .map_err(|e| anyhow::anyhow!("serialising {}: {e}", net.stem))?;
    let bytes = store
        .get_bytes()
        .map_err(|e| anyhow::anyhow!("serialising {}: {e}", net.stem))?;
    let path = dir.join(format!("{}.safetensors", net.stem));
    atomic_write(&path, &bytes)?;
    Ok(path)
}

/// The extra entries the published trainer stores in `encoder.pth`.
#[derive(Debug, serde::Deserialize)]
struct EncoderMeta {
    height: usize,
    width: usize,
    min_depth_bin: f64,
    max_depth_bin: f64,
}

/// Metadata key of the full model configuration in our `encoder.safetensors`.
const CONFIG_KEY: &str = "manydepth_config";

/// Reads a safetensors file's `__metadata__` map (the header is 8 bytes of length, then JSON).
fn safetensors_metadata(path: &Path) -> Result<HashMap<String, String>> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut len = [0u8; 8];
    f.read_exact(&mut len)
        .with_context(|| format!("{}: not a safetensors file", path.display()))?;
    let len = u64::from_le_bytes(len);
    if len > 100 << 20 {
        bail!(
            "{}: not a safetensors file (header of {len} bytes)",
            path.display()
        );
    }
    let mut header = vec![0u8; len as usize];
    f.read_exact(&mut header)
        .with_context(|| format!("{}: truncated safetensors header", path.display()))?;
    let header: serde_json::Value = serde_json::from_slice(&header)
        .with_context(|| format!("{}: not a safetensors file (bad header)", path.display()))?;
    Ok(header
        .get("__metadata__")
        .and_then(|m| serde_json::from_value(m.clone()).ok())
        .unwrap_or_default())
}

/// Works out the model configuration of a folder from its encoder file.
pub fn read_config(dir: &Path, binning: Option<DepthBinning>) -> Result<ModelConfig> {
    let path = network_path(dir, ENCODER).with_context(|| {
        format!(
            "{}: no encoder.pth or encoder.safetensors (is this a ManyDepth model folder?)",
            dir.display()
        )
    })?;
    if is_safetensors(&path) {
        let meta = safetensors_metadata(&path)?;
        let json = meta
            .get(CONFIG_KEY)
            .with_context(|| format!("{}: no '{CONFIG_KEY}' metadata", path.display()))?;
        let mut config: ModelConfig = serde_json::from_str(json)
            .with_context(|| format!("{}: bad '{CONFIG_KEY}' metadata", path.display()))?;
        if let Some(b) = binning {
            config.binning = b;
        }
        return Ok(config);
    }
    let meta: EncoderMeta = PytorchReader::load_config(&path, None).map_err(|e| {
        anyhow::anyhow!("{}: not a ManyDepth encoder checkpoint (height/width/min_depth_bin/max_depth_bin): {e}", path.display())
    })?;
    let reader = PytorchReader::new(&path).map_err(|e| {
        anyhow::anyhow!("{}: not a readable PyTorch checkpoint: {e}", path.display())
    })?;
    let has = |k: &str| reader.get(k).is_some();
    let count = |stage: &str| {
        (0..64)
            .take_while(|i| has(&format!("{stage}.{i}.conv1.weight")))
            .count()
    };
    let bottleneck = has("layer1.1.0.conv3.weight");
    let resnet = match (bottleneck, count("layer3"), count("layer4")) {
        (false, 2, _) => ResnetDepth::R18,
        (false, 6, _) => ResnetDepth::R34,
        (true, 6, _) => ResnetDepth::R50,
        (true, 23, _) => ResnetDepth::R101,
        (true, 36, _) => ResnetDepth::R152,
        (_, n, _) => bail!(
            "{}: unrecognised ResNet ({n} blocks in layer3)",
            path.display()
        ),
    };
    let reduce = reader
        .get("reduce_conv.0.weight")
        .with_context(|| format!("{}: missing tensor 'reduce_conv.0.weight'", path.display()))?;
    let bins = reduce.shape()[1]
        .checked_sub(resnet.channels()[1])
        .filter(|&b| b > 0)
        .with_context(|| {
            format!(
                "{}: 'reduce_conv.0.weight' has an unexpected shape",
                path.display()
            )
        })?;
    Ok(ModelConfig {
        resnet,
        height: meta.height,
        width: meta.width,
        num_depth_bins: bins,
        binning: binning.unwrap_or(DepthBinning::Linear),
        min_depth_bin: meta.min_depth_bin,
        max_depth_bin: meta.max_depth_bin,
    })
}

/// Which networks to load from a model folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Teacher {
    /// Load `mono_encoder`/`mono_depth` if both are there.
    IfPresent,
    Required,
    Skip,
}

/// Loads a model folder (official `.pth` files or our `.safetensors`).
pub fn load_model(
    dir: &Path,
    teacher: Teacher,
    binning: Option<DepthBinning>,
    device: &Device,
) -> Result<ManyDepth> {
    if !dir.is_dir() {
        bail!("{}: model folder not found", dir.display());
    }
    let config = read_config(dir, binning)?;
    let require = |net: NetworkFile| {
        network_path(dir, net).with_context(|| {
            format!(
                "{}: missing {}.pth (or {}.safetensors)",
                dir.display(),
                net.stem,
                net.stem
            )
        })
    };
    let fresh = ManyDepth::new(config, false, device);
    let encoder = load_network(fresh.encoder, &require(ENCODER)?, ENCODER)?;
    let depth = load_network(fresh.depth, &require(DEPTH)?, DEPTH)?;
    let pose = PoseNet {
        encoder: load_network(fresh.pose.encoder, &require(POSE_ENCODER)?, POSE_ENCODER)?,
        decoder: load_network(fresh.pose.decoder, &require(POSE)?, POSE)?,
    };
    let present =
        network_path(dir, MONO_ENCODER).is_some() && network_path(dir, MONO_DEPTH).is_some();
    let mono = match teacher {
        Teacher::Skip => None,
        Teacher::IfPresent if !present => None,
        _ => {
            let m = MonoDepth::new(config.resnet, device);
            Some(MonoDepth {
                encoder: load_network(m.encoder, &require(MONO_ENCODER)?, MONO_ENCODER)?,
                decoder: load_network(m.decoder, &require(MONO_DEPTH)?, MONO_DEPTH)?,
            })
        }
    };
    Ok(ManyDepth {
        config,
        encoder,
        depth,
        pose,
        mono,
    })
}

/// Saves every network of `model` into `dir` as safetensors under the official names; the
/// encoder carries the resolution and depth-bin range like the published `encoder.pth`.
pub fn save_model(model: &ManyDepth, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let c = &model.config;
    let meta = [
        (CONFIG_KEY, serde_json::to_string(c)?),
        ("height", c.height.to_string()),
        ("width", c.width.to_string()),
        ("min_depth_bin", c.min_depth_bin.to_string()),
        ("max_depth_bin", c.max_depth_bin.to_string()),
    ];
    save_network(&model.encoder, dir, ENCODER, &meta)?;
    save_network(&model.depth, dir, DEPTH, &[])?;
    save_network(&model.pose.encoder, dir, POSE_ENCODER, &[])?;
    save_network(&model.pose.decoder, dir, POSE, &[])?;
    if let Some(m) = &model.mono {
        save_network(&m.encoder, dir, MONO_ENCODER, &[])?;
        save_network(&m.decoder, dir, MONO_DEPTH, &[])?;
    }
    Ok(())
}

/// torchvision's ResNet keys (`conv1.weight`, `layer1.0.bn1.weight`, ...) onto a
/// `ResnetEncoder` (`encoder.` + the same).
const TORCHVISION_KEYS: KeyRules = &[("^", "^encoder.")];

/// A torchvision ImageNet ResNet file.
pub const IMAGENET: NetworkFile = NetworkFile {
    stem: "imagenet",
    rules: &[TORCHVISION_KEYS, RESNET_KEYS],
};

/// Loads torchvision's ImageNet checkpoint (e.g. `resnet18-f37072fd.pth`, or the same keys as
/// safetensors) into a fresh single-image encoder; its `fc` is ignored.
pub fn load_imagenet(
    path: &Path,
    depth: ResnetDepth,
    device: &Device,
) -> Result<crate::model::resnet::ResnetEncoder> {
    if !path.is_file() {
        bail!("{}: ImageNet weights not found (torchvision publishes resnet18-f37072fd.pth and friends)", path.display());
    }
    load_network(crate::model::mono_encoder(depth, 1, device), path, IMAGENET)
}
