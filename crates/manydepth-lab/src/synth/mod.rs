//! `manydepth-lab synth`: synthetic driving sequences with ground truth, written in the KITTI raw
//! layout so that `train --dataset kitti`, `export-gt --split eigen-benchmark` and `eval` read
//! them unchanged.
//!
//! ```text
//! OUT/synth.json                                   what was generated (written last)
//! OUT/intrinsics.json                              normalised K (for --intrinsics)
//! OUT/splits/synth/{train,val,test}_files.txt      separate sequences per split
//! OUT/synth/calib_{cam_to_cam,velo_to_cam,imu_to_velo}.txt
//! OUT/synth/synth_drive_NNNN_sync/
//!     image_02/data/%010d.png                      colour
//!     proj_depth/groundtruth/image_02/%010d.png    depth: 16-bit, metres x 256, 0 = sky
//!     moving_mask/image_02/%010d.png               255 on cars that move
//!     poses.txt                                    camera-to-first-camera, KITTI odometry rows
//! ```

pub mod parallax;
pub mod render;
#[cfg(test)]
mod tests;
pub mod world;

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use manydepth::Intrinsics;
use manydepth_io::colour::save_image;
use manydepth_io::output::atomic_write;
use manydepth_train::data::kitti::read_split;

use manydepth_cli::progress::Bar;
use manydepth_cli::values::{count, number32};
pub use render::{Camera, Frame};
pub use world::{World, WorldOptions};

/// The options of `manydepth-lab synth`.
#[derive(Debug, Clone, clap::Args, serde::Serialize, serde::Deserialize)]
pub struct SynthOptions {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Sequences rendered (1 to 10 000).
    #[arg(long, default_value_t = 12, allow_negative_numbers = true, value_parser = count(1, 10_000))]
    pub sequences: usize,
    /// Frames per sequence (3 to 100 000).
    #[arg(long, default_value_t = 200, allow_negative_numbers = true, value_parser = count(3, 100_000))]
    pub frames: usize,
    /// Frame width in pixels (8 to 4096).
    #[arg(long, default_value_t = 640, allow_negative_numbers = true, value_parser = count(8, 4096))]
    pub width: usize,
    /// Frame height in pixels (8 to 4096).
    #[arg(long, default_value_t = 192, allow_negative_numbers = true, value_parser = count(8, 4096))]
    pub height: usize,
    /// Seed of the worlds: the same seed gives the same bytes.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Moving cars per 100 m of street (0 to 100).
    #[arg(long, default_value_t = 4.0, allow_negative_numbers = true, value_parser = number32(0.0, 100.0, false))]
    pub moving_cars: f32,
    /// Stops (camera still, traffic moving) per 100 frames (0 to 50).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = number32(0.0, 50.0, false))]
    pub stops: f32,
    /// The camera's speed relative to the default 0.5-1.5 m per frame (KITTI's at 10 fps);
    /// larger gives more parallax between neighbouring frames (at most 10).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true, value_parser = number32(0.0, 10.0, true))]
    #[serde(default = "one")]
    pub speed_scale: f32,
    /// Sequences held out for validation (after the training ones).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(0, 10_000))]
    pub val_sequences: usize,
    /// Sequences held out for testing (the last ones).
    #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = count(0, 10_000))]
    pub test_sequences: usize,
    /// Every how many frames a test sequence contributes a test frame.
    #[arg(long, default_value_t = 5, allow_negative_numbers = true, value_parser = count(1, 1000))]
    pub test_stride: usize,
    /// Colour rays per pixel along each axis (anti-aliasing; 1 to 8).
    #[arg(long, default_value_t = 2, allow_negative_numbers = true, value_parser = count(1, 8))]
    pub supersample: usize,
    /// Ground truth stops here (0 beyond), like KITTI's LiDAR-based maps and the evaluation cap.
    #[arg(long, default_value_t = 80.0, allow_negative_numbers = true, value_parser = number32(0.0, 1000.0, true))]
    pub max_gt_depth: f32,
    /// Replace an existing data set in --out.
    #[arg(long)]
    pub overwrite: bool,
}

fn one() -> f32 {
    1.0
}

/// Where the calibration and the sequences live under the output folder.
pub const DATE: &str = "synth";

pub fn drive_folder(sequence: usize) -> String {
    format!("{DATE}/{DATE}_drive_{sequence:04}_sync")
}

/// The KITTI normalised intrinsics at a resolution, in pixels.
pub fn camera(width: usize, height: usize) -> Camera {
    let k = Intrinsics::KITTI.k;
    Camera {
        width,
        height,
        fx: (k[0][0] * width as f64) as f32,
        fy: (k[1][1] * height as f64) as f32,
        cx: (k[0][2] * width as f64) as f32,
        cy: (k[1][2] * height as f64) as f32,
    }
}

/// The world of sequence `i` of a data set: its own seed, derived from the data set's.
pub fn world(opts: &SynthOptions, sequence: usize) -> World {
    let seed = opts
        .seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(sequence as u64 * 0x2545_f491_4f6c_dd1d + 1);
    World::generate(
        seed,
        &WorldOptions {
            frames: opts.frames,
            moving_density: opts.moving_cars,
            stops_per_100_frames: opts.stops,
            scenery: true,
            speed_scale: opts.speed_scale,
        },
    )
}

/// What `synth.json` records about each sequence.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SequenceInfo {
    pub folder: String,
    pub split: String,
    pub frames: usize,
    pub stopped_frames: Vec<(usize, usize)>,
    pub moving_cars: usize,
    pub distance_m: f32,
}

#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct SynthManifest {
    pub options: SynthOptions,
    /// Normalised intrinsics (the KITTI ones the loaders assume).
    pub intrinsics: [[f64; 3]; 3],
    pub sequences: Vec<SequenceInfo>,
}

fn split_of(opts: &SynthOptions, sequence: usize) -> &'static str {
    let train = opts.sequences - opts.test_sequences - opts.val_sequences;
    if sequence < train {
        "train"
    } else if sequence < train + opts.val_sequences {
        "val"
    } else {
        "test"
    }
}

/// Pose rows as KITTI odometry's poses files: 3x4 camera-to-world, world = first camera.
fn poses_text(world: &World) -> String {
    let (r0, c0) = world.camera.pose(0);
    let mut out = String::new();
    for t in 0..world.camera.frames() {
        let (r, c) = world.camera.pose(t);
        // R0^T R and R0^T (c - c0).
        let mut m = [[0.0f32; 4]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().take(3).enumerate() {
                *v = (0..3).map(|k| r0[k][i] * r[k][j]).sum();
            }
            row[3] = (0..3).map(|k| r0[k][i] * (c[k] - c0[k])).sum();
        }
        let line: Vec<String> = m.iter().flatten().map(|v| format!("{v:e}")).collect();
        out.push_str(&line.join(" "));
        out.push('\n');
    }
    out
}

fn calib_files(cam: &Camera) -> [(&'static str, String); 3] {
    let p = format!(
        "{:e} 0.000000e+00 {:e} 0.000000e+00 0.000000e+00 {:e} {:e} 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00",
        cam.fx, cam.cx, cam.fy, cam.cy
    );
    let eye = "1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00";
    let size = format!("{:e} {:e}", cam.width as f32, cam.height as f32);
    let mut cam_to_cam = String::from("calib_time: synthetic\n");
    for i in 0..4 {
        cam_to_cam.push_str(&format!(
            "S_rect_0{i}: {size}\nR_rect_0{i}: {eye}\nP_rect_0{i}: {p}\n"
        ));
    }
    [
        ("calib_cam_to_cam.txt", cam_to_cam),
        (
            "calib_velo_to_cam.txt",
            // Velodyne axes (x forward, y left, z up) in camera axes.
            "calib_time: synthetic\nR: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n".to_string(),
        ),
        (
            "calib_imu_to_velo.txt",
            format!("calib_time: synthetic\nR: {eye}\nT: 0 0 0\n"),
        ),
    ]
}

/// Writes one frame's colour, depth and mask atomically.
pub fn write_frame(frame: &Frame, drive: &Path, t: usize, max_depth: f32) -> Result<()> {
    let name = format!("{t:010}.png");
    let (w, h) = (frame.rgb.width(), frame.rgb.height());
    save_image(&frame.rgb, &drive.join("image_02/data").join(&name))?;
    let depth: Vec<u16> = frame
        .depth
        .iter()
        .map(|d| {
            let v = (d * 256.0).round();
            if *d <= 0.0 || *d > max_depth || v > u16::MAX as f32 {
                0
            } else {
                v as u16
            }
        })
        .collect();
    let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, depth)
        .expect("one depth per pixel");
    save_image(
        &depth,
        &drive.join("proj_depth/groundtruth/image_02").join(&name),
    )?;
    let mask: Vec<u8> = frame
        .moving
        .iter()
        .map(|&m| if m { 255 } else { 0 })
        .collect();
    let mask = image::GrayImage::from_raw(w, h, mask).expect("one mask value per pixel");
    save_image(&mask, &drive.join("moving_mask/image_02").join(&name))?;
    Ok(())
}

/// `manydepth-lab synth`.
pub fn run(opts: &SynthOptions) -> Result<()> {
    let start = std::time::Instant::now();
    let manifest = run_synth(opts)?;
    let frames: usize = manifest.sequences.iter().map(|s| s.frames).sum();
    println!(
        "wrote {frames} frames in {} sequences to {} in {:.1} s (splits: {})",
        manifest.sequences.len(),
        opts.out.display(),
        start.elapsed().as_secs_f64(),
        opts.out.join("splits/synth").display()
    );
    let test = read_split(&opts.out.join("splits/synth/test_files.txt"))?;
    let at_size = parallax::measure(&opts.out, &test, 1, opts.width, opts.height)?;
    println!(
        "test frames, for a network at {}x{}: {at_size}",
        opts.width, opts.height
    );
    Ok(())
}

impl SynthOptions {
    /// Every number in range, before anything is rendered.
    pub fn validate(&self) -> Result<()> {
        let held_out = self.test_sequences.checked_add(self.val_sequences);
        if held_out.is_none_or(|h| h >= self.sequences) {
            bail!(
                "--sequences {} leaves no training sequence after {} validation and {} test ones",
                self.sequences,
                self.val_sequences,
                self.test_sequences
            );
        }
        if self.frames < 3 || self.width < 8 || self.height < 8 {
            bail!("--frames, --width, --height: need at least 3 frames of 8x8 pixels");
        }
        if self.supersample == 0 || self.test_stride == 0 {
            bail!("--supersample and --test-stride must be at least 1");
        }
        let finite_positive = |v: f32| v.is_finite() && v >= 0.0;
        if !(finite_positive(self.moving_cars) && finite_positive(self.stops)) {
            bail!("--moving-cars and --stops must be finite and not negative");
        }
        if !(self.speed_scale.is_finite() && self.speed_scale > 0.0 && self.speed_scale <= 10.0) {
            bail!(
                "--speed-scale must be above 0 and at most 10 (got {})",
                self.speed_scale
            );
        }
        if !(self.max_gt_depth.is_finite() && self.max_gt_depth > 0.0) {
            bail!("--max-gt-depth must be finite and positive");
        }
        // A frame's colour rays (three floats each), its depth, mask and image.
        let per_frame = self.width * self.height * (self.supersample.pow(2) * 12 + 16);
        manydepth_cli::memory::check_fits("rendering a frame", per_frame as u64)?;
        use manydepth_io::output::{check, Output};
        check(&[], &[Output::replaced("--out", &self.out)])?;
        Ok(())
    }
}

/// Bytes a data set of these options takes on disk, about: each frame's colour PNG (about
/// 2.5 bytes a pixel for rendered streets), 16-bit depth PNG and mask.
fn disk_estimate(opts: &SynthOptions) -> u64 {
    let pixels = (opts.width * opts.height) as u64;
    (opts.sequences * opts.frames) as u64 * pixels * 4 + (1 << 20)
}

/// Generates the data set: rendered into a temporary folder beside `--out`, which takes its
/// place when every file is written (`synth.json` last), so that a failure or an interrupt
/// leaves what was there before. An earlier data set there is replaced with `overwrite`;
/// anything else there is never removed.
pub fn run_synth(opts: &SynthOptions) -> Result<SynthManifest> {
    opts.validate()?;
    let target = &opts.out;
    if target.exists() {
        let empty = std::fs::read_dir(target).is_ok_and(|mut d| d.next().is_none());
        if target.join("synth.json").is_file() && !opts.overwrite {
            bail!(
                "{}: a data set is already there (--overwrite replaces it)",
                target.display()
            );
        }
        if !(empty || target.join("synth.json").is_file()) {
            bail!(
                "--out {}: holds other files than a data set of this program; choose an empty or \
                 new folder",
                target.display()
            );
        }
    }
    manydepth_io::resources::check_disk("the data set", target, disk_estimate(opts))?;
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned());
    let staging = target.with_file_name(format!(
        ".{}.tmp-{}",
        name.unwrap_or_default(),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
    manydepth_io::output::register_scratch(&staging);
    let result = render_into(opts, &staging).and_then(|manifest| {
        if target.exists() {
            std::fs::remove_dir_all(target)
                .with_context(|| format!("replacing {}", target.display()))?;
        }
        std::fs::rename(&staging, target)
            .with_context(|| format!("moving the data set into {}", target.display()))?;
        Ok(manifest)
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    manydepth_io::output::forget_scratch(&staging);
    result
}

/// Renders every file of the data set into `out`.
fn render_into(opts: &SynthOptions, out: &Path) -> Result<SynthManifest> {
    let manifest_path = out.join("synth.json");
    let cam = camera(opts.width, opts.height);
    for (name, text) in calib_files(&cam) {
        atomic_write(&out.join(DATE).join(name), text.as_bytes())?;
    }
    let mut bar = Bar::default();
    bar.start("frames", (opts.sequences * opts.frames) as u64);
    let mut splits: [(String, Vec<String>); 3] =
        ["train", "val", "test"].map(|s| (s.to_string(), vec![]));
    let mut sequences = vec![];
    for s in 0..opts.sequences {
        let world = world(opts, s);
        let folder = drive_folder(s);
        let drive = out.join(&folder);
        for t in 0..opts.frames {
            write_frame(
                &world.render(t, &cam, opts.supersample),
                &drive,
                t,
                opts.max_gt_depth,
            )
            .with_context(|| format!("sequence {s} frame {t}"))?;
            bar.advance(1, "");
        }
        atomic_write(&drive.join("poses.txt"), poses_text(&world).as_bytes())?;
        let split = split_of(opts, s);
        let lines = &mut splits
            .iter_mut()
            .find(|(n, _)| n == split)
            .expect("known split")
            .1;
        for t in 1..opts.frames - 1 {
            let keep = match split {
                "test" => (t - 1) % opts.test_stride == 0,
                // As the published training splits, frames where the camera stands still are
                // left out of training (the static-camera augmentation covers them).
                _ => world.camera.step_length(t) > 0.2 && world.camera.step_length(t + 1) > 0.2,
            };
            if keep {
                lines.push(format!("{folder} {t} l"));
            }
        }
        sequences.push(SequenceInfo {
            folder,
            split: split.to_string(),
            frames: opts.frames,
            stopped_frames: world.stops.clone(),
            moving_cars: world.cars.iter().filter(|c| c.moving()).count(),
            distance_m: world.camera.z[opts.frames - 1],
        });
    }
    bar.finish();
    for (name, lines) in &splits {
        let mut text = lines.join("\n");
        text.push('\n');
        atomic_write(
            &out.join("splits/synth").join(format!("{name}_files.txt")),
            text.as_bytes(),
        )?;
    }
    let k = Intrinsics::KITTI.k;
    atomic_write(
        &out.join("intrinsics.json"),
        serde_json::to_string_pretty(&k)?.as_bytes(),
    )?;
    let manifest = SynthManifest {
        options: opts.clone(),
        intrinsics: k,
        sequences,
    };
    atomic_write(
        &manifest_path,
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )?;
    Ok(manifest)
}
