//! `manydepth video`: depth for every frame of a sequence, streamed.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use image::RgbImage;
use manydepth::image::load_rgb;
use manydepth::image::{resize_bilinear, resize_lanczos, to_tensor};
use manydepth::to_vec;
use manydepth::{
    DepthStream, Device, Intrinsics, ManyDepth, Mode, Prediction, StreamOptions, Tensor,
};
use manydepth_io::colour::{colorize, percentile, stage_image, ColourMap};
use manydepth_io::frames::{has_extension, list_frames};
use manydepth_io::output::{self, Output, Transaction};

use crate::npy::{read_npy, stage_npy};
use crate::pointcloud::{ground_plane_scale, ply_bytes};
use crate::progress::Bar;
use crate::values::{count, number};
use crate::{guard, DeviceArgs};
use manydepth::geometry::Pinhole;

const VIDEO_EXTENSIONS: &[&str] = &["mp4", "mkv", "avi", "mov", "webm", "m4v", "mpg", "mpeg"];

/// The ffmpeg executable: `MANYDEPTH_FFMPEG` if set, else `ffmpeg` on the PATH.
fn ffmpeg() -> Result<String> {
    let exe = std::env::var("MANYDEPTH_FFMPEG").unwrap_or_else(|_| "ffmpeg".into());
    match Command::new(&exe).arg("-version").output() {
        Ok(out) if out.status.success() => Ok(exe),
        _ => bail!(
            "ffmpeg not found ('{exe}'): video files are decoded and encoded by ffmpeg; install it \
             (Debian/Ubuntu: apt-get install ffmpeg) or pass a folder of frames instead"
        ),
    }
}

/// A private temporary folder of this process (never a name in the user's folders), removed
/// when dropped and by the interrupt handler.
struct Scratch(tempfile::TempDir);

impl Scratch {
    fn new() -> Result<Self> {
        let dir = tempfile::Builder::new()
            .prefix("manydepth-video-")
            .tempdir()
            .context("making a temporary folder")?;
        manydepth_io::output::register_scratch(dir.path());
        Ok(Scratch(dir))
    }

    fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        manydepth_io::output::forget_scratch(self.0.path());
    }
}

/// The frames of `input`: a folder (sorted naturally), a glob pattern, one image, or a video
/// file, which ffmpeg decodes into `scratch`.
fn frames_of(input: &str, scratch: &Scratch) -> Result<Vec<PathBuf>> {
    let path = Path::new(input);
    if !(path.is_file() && has_extension(path, VIDEO_EXTENSIONS)) {
        return Ok(list_frames(input)?);
    }
    let exe = ffmpeg()?;
    let scratch = scratch.path();
    let out = Command::new(exe)
        .args(["-loglevel", "error", "-y", "-i"])
        .arg(path)
        .arg(scratch.join("%06d.png"))
        .output()
        .context("running ffmpeg")?;
    if !out.status.success() {
        bail!(
            "{input}: ffmpeg could not decode it: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(list_frames(&scratch.to_string_lossy())?)
}

/// What `manydepth video` is asked to do.
#[derive(Debug, Clone, clap::Args)]
pub struct VideoArgs {
    /// Model folder, or the name of one of the authors' models (`manydepth weights list`),
    /// fetched on first use.
    #[arg(long)]
    pub model: PathBuf,
    /// A folder of frames (sorted naturally), a glob such as 'frames/*.jpg', or a video file
    /// (decoded with ffmpeg).
    #[arg(long)]
    pub input: String,
    /// Normalised intrinsics JSON (3x3), as for `infer`.
    #[arg(long)]
    pub intrinsics: PathBuf,
    /// Output folder.
    #[arg(long, default_value = "video_out")]
    pub out: PathBuf,
    /// Force a mode for every frame (default: multi, mono for the first frame).
    #[arg(long, value_parser = crate::values::one_of::<Mode>())]
    pub mode: Option<Mode>,
    /// Previous frames matched in the cost volume (the published models use 1).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(1, StreamOptions::MAX_MATCHING_FRAMES as u64))]
    pub matching_frames: usize,
    /// The lookup frame of frame t is t - stride (skip frames of fast video to reach the
    /// ~10 fps motion KITTI-trained models expect).
    #[arg(long, default_value_t = 1, allow_negative_numbers = true, value_parser = count(1, StreamOptions::MAX_STRIDE as u64))]
    pub stride: usize,
    /// Show each input frame above its depth.
    #[arg(long)]
    pub side_by_side: bool,
    /// Also encode the colour frames as this video (ffmpeg), e.g. depth.mp4.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Also write the colour frames as this animated GIF.
    #[arg(long)]
    pub gif: Option<PathBuf>,
    /// Frame rate of the video and GIF.
    #[arg(long, default_value_t = 10.0, allow_negative_numbers = true, value_parser = number(0.0, 240.0, true))]
    pub fps: f64,
    /// Write a coloured point cloud (.ply) per frame.
    #[arg(long)]
    pub save_ply: bool,
    /// Points farther than this (after scaling) are left out of the point clouds.
    #[arg(long, default_value_t = 80.0, allow_negative_numbers = true, value_parser = number(0.0, 100_000.0, true))]
    pub max_depth: f64,
    /// Multiply network depth by this to get metres.
    #[arg(long, allow_negative_numbers = true, value_parser = number(0.0, 1e6, true))]
    pub metric_scale: Option<f64>,
    /// Estimate the metric scale per frame from the ground plane, the camera being this many
    /// metres above it (KITTI: 1.65).
    #[arg(long, conflicts_with = "metric_scale", allow_negative_numbers = true, value_parser = number(0.0, 100.0, true))]
    pub camera_height: Option<f64>,
    /// Test-time refinement (the paper's +TTR, 50 steps): before each frame is predicted, the
    /// depth and pose encoders take this many self-supervised steps on it and its neighbours
    /// (the frames `stride` before and after); needs the model's teacher. 0: none.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = count(0, 1000))]
    pub ttr_steps: usize,
    #[command(flatten)]
    pub device: DeviceArgs,
}

impl VideoArgs {
    /// Every number in range and every output location writable, before any frame is read.
    fn validate(&self) -> Result<()> {
        let positive = |name: &str, v: f64| -> Result<()> {
            if !(v.is_finite() && v > 0.0) {
                bail!("--{name}: must be finite and positive (got {v})");
            }
            Ok(())
        };
        positive("fps", self.fps)?;
        positive("max-depth", self.max_depth)?;
        if let Some(s) = self.metric_scale {
            positive("metric-scale", s)?;
        }
        if let Some(h) = self.camera_height {
            positive("camera-height", h)?;
        }
        let input = Path::new(&self.input);
        let mut outputs = vec![Output::folder("--out", &self.out)];
        outputs.extend(self.video.as_deref().map(|v| Output::file("--video", v)));
        outputs.extend(self.gif.as_deref().map(|g| Output::file("--gif", g)));
        let mut inputs = vec![
            ("--input", input),
            ("--intrinsics", self.intrinsics.as_path()),
        ];
        // A model given by name is in the cache, which no output may be in either.
        let model = manydepth::weights::ModelRef::of(&self.model)
            .map(|m| match m {
                manydepth::weights::ModelRef::Folder(dir) => dir.to_path_buf(),
                manydepth::weights::ModelRef::Published(p) => p.folder(),
            })
            .unwrap_or_else(|_| self.model.clone());
        inputs.push(("--model", &model));
        output::check(&inputs, &outputs)?;
        if !(input.is_file() && has_extension(input, VIDEO_EXTENSIONS)) {
            guard::folder_apart("--out", &self.out, &list_frames(&self.input)?)?;
        }
        if self.video.is_some() {
            ffmpeg()?;
        }
        Ok(())
    }
}

/// What was written, per frame.
pub struct VideoSummary {
    pub frames: usize,
    pub seconds: f64,
    pub files: Vec<PathBuf>,
}

struct Done {
    stem: String,
    disp: PathBuf,
    source: PathBuf,
    size: (u32, u32),
    min: f32,
    p95: f32,
}

/// `manydepth video`: the stream over every frame, then the summary.
pub fn run(args: &VideoArgs) -> Result<()> {
    args.validate()?;
    let device = args.device.open()?;
    let args = &VideoArgs {
        model: crate::weights::model_folder(&args.model)?,
        ..args.clone()
    };
    let summary = run_video(args, &device)?;
    println!(
        "{} frames in {:.1} s ({:.2} frames/s); {} files in {}",
        summary.frames,
        summary.seconds,
        summary.frames as f64 / summary.seconds.max(1e-9),
        summary.files.len(),
        args.out.display()
    );
    Ok(())
}

/// Depth for the frames of a sequence, one after the other.
pub trait FramePredictor {
    /// The prediction for frame `index` of the sequence, `[1, 3, height, width]` at the
    /// network's size.
    fn next(&mut self, index: usize, frame: Tensor<4>) -> Result<Prediction>;
}

/// The online stream: each frame matched against the one `stride` before, whose features it
/// kept.
struct Streamed<'m> {
    stream: DepthStream<&'m ManyDepth>,
    mode: Option<Mode>,
}

impl FramePredictor for Streamed<'_> {
    fn next(&mut self, _: usize, frame: Tensor<4>) -> Result<Prediction> {
        Ok(self.stream.push(frame, self.mode)?)
    }
}

/// What is written for each frame, and what the rest of the run needs of it. Every output is
/// staged in one transaction, committed when the whole sequence is done.
struct FrameOutputs<'a> {
    req: &'a VideoArgs,
    camera: Pinhole,
    size: (usize, usize),
    outputs: Transaction,
    files: Vec<PathBuf>,
    done: Vec<Done>,
    /// The last metric scale the ground plane gave (for frames whose ground is hidden).
    last_scale: Option<f64>,
    without_ground: Vec<String>,
}

impl FrameOutputs<'_> {
    /// Writes the disparity and depth arrays (and the point cloud) of one frame.
    fn write(
        &mut self,
        path: &Path,
        img: &RgbImage,
        small: &RgbImage,
        pred: Prediction,
    ) -> Result<()> {
        let req = self.req;
        let stem = stem_of(path);
        let FrameFiles {
            disp: disp_path,
            depth: depth_path,
            ..
        } = FrameFiles::of(&req.out, &stem);
        let disp = to_vec(pred.disp[0].clone());
        let staged = stage_npy(&mut self.outputs, &disp_path, pred.disp[0].clone())?;
        stage_npy(&mut self.outputs, &depth_path, pred.depth.clone())?;
        self.files.extend([disp_path, depth_path]);
        if req.save_ply {
            self.write_point_cloud(&stem, &to_vec(pred.depth), small)?;
        }
        self.done.push(Done {
            stem,
            disp: staged,
            source: path.to_path_buf(),
            size: img.dimensions(),
            min: disp.iter().copied().fold(f32::INFINITY, f32::min),
            p95: percentile(&disp, 95.0),
        });
        Ok(())
    }

    /// The frame's point cloud at the scale the options give.
    fn write_point_cloud(&mut self, stem: &str, depth: &[f32], small: &RgbImage) -> Result<()> {
        let req = self.req;
        let w = self.size.0;
        let scale = match (req.camera_height, req.metric_scale) {
            // A frame whose ground is hidden keeps the last frame's scale.
            (Some(height), _) => {
                ground_plane_scale(depth, w, &self.camera, height).or(self.last_scale)
            }
            (None, Some(s)) => Some(s),
            (None, None) => Some(1.0),
        };
        self.last_scale = scale;
        match scale {
            Some(scale) => {
                let scaled: Vec<f32> = depth.iter().map(|d| d * scale as f32).collect();
                let ply = FrameFiles::of(&req.out, stem).cloud;
                let (bytes, _) = ply_bytes(&scaled, w, &self.camera, small, req.max_depth);
                self.outputs.write(&ply, &bytes)?;
                self.files.push(ply);
            }
            None => self.without_ground.push(stem.to_string()),
        }
        Ok(())
    }
}

/// The files a frame gets in the output folder: the one naming rule, for writing them and for
/// checking that no other output is one of them.
struct FrameFiles {
    disp: PathBuf,
    depth: PathBuf,
    cloud: PathBuf,
    colour: PathBuf,
}

impl FrameFiles {
    fn of(out: &Path, stem: &str) -> Self {
        FrameFiles {
            disp: out.join(format!("{stem}_disp.npy")),
            depth: out.join(format!("{stem}_depth.npy")),
            cloud: out.join(format!("{stem}.ply")),
            colour: out.join(format!("{stem}_disp.png")),
        }
    }
}

fn stem_of(frame: &Path) -> String {
    frame
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Refuses `--video` or `--gif` where it is one of the frames' own files, before any frame is
/// predicted: two outputs of one command on one path.
fn check_apart_from_frames(req: &VideoArgs, frames: &[PathBuf]) -> Result<()> {
    let named = [("--video", &req.video), ("--gif", &req.gif)];
    let named: Vec<(&str, PathBuf)> = named
        .iter()
        .filter_map(|(option, path)| Some((*option, output::resolved(path.as_deref()?))))
        .collect();
    if named.is_empty() {
        return Ok(());
    }
    for frame in frames {
        let files = FrameFiles::of(&req.out, &stem_of(frame));
        let mut written = vec![files.disp, files.depth, files.colour];
        if req.save_ply {
            written.push(files.cloud);
        }
        for file in written {
            let file = output::resolved(&file);
            if let Some((option, path)) = named.iter().find(|(_, p)| *p == file) {
                bail!(
                    "{option} {}: is also a file written for frame {}: two outputs of one \
                     command on one path (choose another name)",
                    path.display(),
                    frame.display()
                );
            }
        }
    }
    Ok(())
}

/// Every frame's name and size before any is predicted: the frames must exist, have readable
/// headers and one size, and the stride must leave some frame a lookup frame. Returns the size.
fn scan_frames(req: &VideoArgs, frames: &[PathBuf]) -> Result<(u32, u32)> {
    let size = |path: &Path| {
        image::image_dimensions(path)
            .with_context(|| format!("{}: not a readable image", path.display()))
    };
    let first = size(&frames[0])?;
    for path in &frames[1..] {
        let other = size(path)?;
        if other != first {
            bail!(
                "{}: frame is {}x{}, the sequence's first frame ({}) {}x{}",
                path.display(),
                other.0,
                other.1,
                frames[0].display(),
                first.0,
                first.1
            );
        }
    }
    if req.stride >= frames.len() && req.mode != Some(Mode::Mono) {
        bail!(
            "--stride {}: the sequence has {} frames, so no frame has one {} before it to match \
             (every frame would be predicted in mono mode; use --mode mono for that)",
            req.stride,
            frames.len(),
            req.stride
        );
    }
    Ok(first)
}

/// Reads frame `path`, which must have the sequence's first frame's size.
fn read_frame(path: &Path, first: Option<&Done>) -> Result<RgbImage> {
    let img = load_rgb(path)?;
    if let Some(first) = first {
        if img.dimensions() != first.size {
            bail!(
                "{}: frame is {}x{}, the sequence's first frame {}x{}",
                path.display(),
                img.width(),
                img.height(),
                first.size.0,
                first.size.1
            );
        }
    }
    Ok(img)
}

/// Predicts every frame. A frame that cannot be read or has another size than the first ends
/// the run with its name; the outputs of the frames before it are kept and the colour images,
/// video and GIF are still made from them.
fn run_video(req: &VideoArgs, device: &Device) -> Result<VideoSummary> {
    let scratch = Scratch::new()?;
    let frames = frames_of(&req.input, &scratch)?;
    let size = scan_frames(req, &frames)?;
    check_apart_from_frames(req, &frames)?;
    let intrinsics = Intrinsics::from_json_file_for_image(&req.intrinsics, size)?;
    let model = ManyDepth::load(&req.model, device)?;
    let (w, h) = (model.config().width, model.config().height);
    crate::infer::check_size(&frames[0], size, w, h)?;
    let mut predictor: Box<dyn FramePredictor + '_> = match req.ttr_steps {
        0 => Box::new(Streamed {
            stream: DepthStream::new(
                &model,
                &intrinsics,
                StreamOptions {
                    matching_frames: req.matching_frames,
                    stride: req.stride,
                },
            )?,
            mode: req.mode,
        }),
        steps => Box::new(crate::refine::Refined::new(
            req, &frames, intrinsics, steps, device,
        )?),
    };
    let mut out = FrameOutputs {
        req,
        camera: intrinsics.pinhole(w, h),
        size: (w, h),
        outputs: Transaction::new(),
        files: vec![],
        done: vec![],
        last_scale: None,
        without_ground: vec![],
    };
    let mut bar = Bar::default();
    bar.start("frames", frames.len() as u64);
    let start = Instant::now();
    let mut failure = None;
    for (index, path) in frames.iter().enumerate() {
        let step = (|| -> Result<()> {
            let img = read_frame(path, out.done.first())?;
            let small = resize_lanczos(&img, w as u32, h as u32);
            let pred = predictor.next(index, to_tensor(&small, device))?;
            crate::infer::finite(&pred.disp[0], &req.model)?;
            if index == 0 {
                crate::infer::warn_if_constant(&pred, &req.model);
            }
            out.write(path, &img, &small, pred)
        })();
        if let Err(e) = step {
            failure = Some(e);
            break;
        }
        bar.advance(1, "");
    }
    bar.finish();
    if !out.without_ground.is_empty() {
        eprintln!(
            "warning: no ground plane found in {} frame(s) before a scale was known, so no point cloud for: {}",
            out.without_ground.len(),
            out.without_ground.join(", ")
        );
    }
    let seconds = start.elapsed().as_secs_f64();
    if let Some(e) = failure {
        return Err(e.context(format!(
            "stopped after {} frames; nothing was written",
            out.done.len()
        )));
    }
    let mut files = out.files;
    files.extend(render(req, &out.done, &mut out.outputs, &scratch, device)?);
    out.outputs.commit()?;
    Ok(VideoSummary {
        frames: out.done.len(),
        seconds,
        files,
    })
}

/// Colour images with one colour scale for the whole sequence, then the video and GIF.
fn render(
    req: &VideoArgs,
    done: &[Done],
    outputs: &mut Transaction,
    scratch: &Scratch,
    device: &Device,
) -> Result<Vec<PathBuf>> {
    if done.is_empty() {
        return Ok(vec![]);
    }
    let vmin = done.iter().map(|d| d.min).fold(f32::INFINITY, f32::min);
    let vmax = done.iter().map(|d| d.p95).fold(f32::NEG_INFINITY, f32::max);
    let mut files = vec![];
    let mut sequence = vec![];
    for d in done {
        let disp = read_npy(&d.disp)?;
        let shape = disp.shape().to_vec();
        let t = Tensor::<4>::from_data(
            burn::tensor::TensorData::new(disp.into_raw_vec_and_offset().0, shape),
            device,
        );
        let (ow, oh) = d.size;
        let full = to_vec(resize_bilinear(t, oh as usize, ow as usize));
        let mut img = colorize(&full, ow, oh, vmin, vmax, ColourMap::Magma);
        if req.side_by_side {
            img = stack_vertically(&load_rgb(&d.source)?, &img);
        }
        let path = FrameFiles::of(&req.out, &d.stem).colour;
        let staged = stage_image(outputs, &img, &path)?;
        files.push(path);
        sequence.push(staged);
    }
    if let Some(video) = &req.video {
        let staged = outputs.stage(video)?;
        encode_video(&sequence, &staged, video, req.fps, scratch)?;
        files.push(video.clone());
    }
    if let Some(gif) = &req.gif {
        write_gif(&sequence, &outputs.stage(gif)?, req.fps)?;
        files.push(gif.clone());
    }
    Ok(files)
}

fn stack_vertically(top: &RgbImage, bottom: &RgbImage) -> RgbImage {
    let w = top.width().max(bottom.width());
    let mut out = RgbImage::new(w, top.height() + bottom.height());
    image::imageops::overlay(&mut out, top, 0, 0);
    image::imageops::overlay(&mut out, bottom, 0, top.height() as i64);
    out
}

/// Encodes images (all one size) to a video with ffmpeg (H.264, yuv420p when it has it),
/// written to `staged`, the output `video`'s temporary name.
fn encode_video(
    frames: &[PathBuf],
    staged: &Path,
    video: &Path,
    fps: f64,
    scratch: &Scratch,
) -> Result<()> {
    let exe = ffmpeg()?;
    let scratch = scratch.path().join("encode");
    std::fs::create_dir_all(&scratch)?;
    for (i, f) in frames.iter().enumerate() {
        let link = scratch.join(format!("{i:06}.png"));
        let _ = std::fs::remove_file(&link);
        std::fs::copy(f, &link).with_context(|| format!("staging {}", f.display()))?;
    }
    let result = (|| -> Result<()> {
        let ext = video.extension().and_then(|e| e.to_str()).unwrap_or("mp4");
        let tmp = staged;
        let out = Command::new(&exe)
            .args([
                "-loglevel",
                "error",
                "-y",
                "-framerate",
                &fps.to_string(),
                "-i",
            ])
            .arg(scratch.join("%06d.png"))
            // Even sizes for yuv420p.
            .args([
                "-vf",
                "pad=ceil(iw/2)*2:ceil(ih/2)*2",
                "-pix_fmt",
                "yuv420p",
                "-f",
            ])
            .arg(match ext {
                "mkv" => "matroska",
                "mov" => "mov",
                "avi" => "avi",
                "webm" => "webm",
                _ => "mp4",
            })
            .arg(tmp)
            .output()
            .context("running ffmpeg")?;
        if !out.status.success() {
            bail!(
                "ffmpeg could not encode: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(())
    })();
    let _ = std::fs::remove_dir_all(&scratch);
    result
}

/// An animated GIF of the images, at most 640 pixels wide.
fn write_gif(frames: &[PathBuf], path: &Path, fps: f64) -> Result<()> {
    let mut file = std::io::BufWriter::new(std::fs::File::create(path)?);
    {
        let mut encoder = image::codecs::gif::GifEncoder::new_with_speed(&mut file, 10);
        encoder.set_repeat(image::codecs::gif::Repeat::Infinite)?;
        let delay = image::Delay::from_numer_denom_ms((1000.0 / fps.max(0.1)) as u32, 1);
        for f in frames {
            let mut img = load_rgb(f)?;
            if img.width() > 640 {
                let h = (img.height() as f64 * 640.0 / img.width() as f64).round() as u32;
                img = resize_lanczos(&img, 640, h.max(1));
            }
            let rgba = image::DynamicImage::ImageRgb8(img).to_rgba8();
            encoder.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))?;
        }
    }
    std::io::Write::flush(&mut file).with_context(|| format!("writing {}", path.display()))
}
