//! The networks a run starts from: fresh from the seed, ImageNet encoders, and networks taken
//! from earlier model folders.

use std::path::Path;

use burn::tensor::Device;
use manydepth::checkpoint::{load_imagenet, load_network, network_path, read_config};
use manydepth::geometry::DepthRange;
use manydepth::model::ResnetDepth;

use super::options::{EncoderInit, LoadWeights, Network, TrainOptions};
use crate::error::{Error, Result};
use crate::step::TrainModels;

/// The networks a run starts from: fresh (following `--seed`), ImageNet-initialised, and with
/// the networks `--models-to-load` names from `--load-weights-folder` and the teacher of
/// `--mono-weights-folder`. Returns them with the cost volume's range to start from.
pub fn initial_models(opts: &TrainOptions, device: &Device) -> Result<(TrainModels, DepthRange)> {
    device.seed(opts.schedule.seed);
    let config = opts.model_config(DepthRange::INITIAL_BINS);
    let mut models = TrainModels::new(config, device);
    if let EncoderInit::ImageNet(file) = &opts.model.encoder_init {
        init_from_imagenet(&mut models, file, config.resnet, device)?;
    }
    let mut bins = DepthRange::INITIAL_BINS;
    // Only the networks asked for are read: a folder may hold just those.
    let file = |dir: &Path, net: Network| {
        network_path(dir, net).ok_or_else(|| {
            Error::file(
                dir,
                format!(
                    "no {0}.safetensors or {0}.pth, which is to be loaded",
                    net.stem()
                ),
            )
        })
    };
    if let Some(LoadWeights { folder, networks }) = &opts.model.load_weights {
        let m = &mut models;
        for &network in networks {
            match network {
                Network::Encoder => {
                    bins = read_config(folder, Some(opts.step.binning))?.bins;
                    m.encoder = load_network(
                        m.encoder.clone(),
                        &file(folder, Network::Encoder)?,
                        Network::Encoder,
                    )?;
                }
                Network::Depth => {
                    m.depth = load_network(
                        m.depth.clone(),
                        &file(folder, Network::Depth)?,
                        Network::Depth,
                    )?;
                }
                Network::PoseEncoder => {
                    let f = file(folder, Network::PoseEncoder)?;
                    m.pose.encoder =
                        load_network(m.pose.encoder.clone(), &f, Network::PoseEncoder)?;
                }
                Network::Pose => {
                    let f = file(folder, Network::Pose)?;
                    // A saved decoder is the published one: back to this run's parametrisation.
                    m.pose.decoder = load_network(m.pose.decoder.clone(), &f, Network::Pose)?
                        .with_translation_scaled(1.0 / opts.step.pose_translation_scale);
                }
                Network::MonoEncoder => {
                    let f = file(folder, Network::MonoEncoder)?;
                    m.mono.encoder =
                        load_network(m.mono.encoder.clone(), &f, Network::MonoEncoder)?;
                }
                Network::MonoDepth => {
                    let f = file(folder, Network::MonoDepth)?;
                    m.mono.decoder = load_network(m.mono.decoder.clone(), &f, Network::MonoDepth)?;
                }
            }
        }
    }
    if let Some(dir) = &opts.model.mono_weights_folder {
        let m = &mut models.mono;
        m.encoder = load_network(
            m.encoder.clone(),
            &file(dir, Network::MonoEncoder)?,
            Network::MonoEncoder,
        )?;
        m.decoder = load_network(
            m.decoder.clone(),
            &file(dir, Network::MonoDepth)?,
            Network::MonoDepth,
        )?;
    }
    Ok((models, bins))
}

/// ImageNet weights in every encoder, as the published code builds them: the teacher's as they
/// are, the pose encoder's over its two stacked frames, the matching encoder's stem and stages
/// (its reduce_conv stays random). Each network loads its own copy, so parameter ids (and
/// optimiser states) stay distinct.
fn init_from_imagenet(
    models: &mut TrainModels,
    file: &Path,
    depth: ResnetDepth,
    device: &Device,
) -> Result<()> {
    models.mono.encoder = load_imagenet(file, depth, 1, device)?;
    models.pose.encoder = load_imagenet(file, depth, 2, device)?;
    models.encoder = models
        .encoder
        .clone()
        .with_backbone(load_imagenet(file, depth, 1, device)?)?;
    Ok(())
}
