//! `manydepth_rs`: ManyDepth from Python, without PyTorch. The model crate's inference core
//! behind a small API: numpy arrays (or image files) in, numpy arrays out, the online stream,
//! and one exception class per kind of error. The interpreter's lock is released while the
//! networks run, so a model serves several Python threads at once.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use image::RgbImage;
use manydepth::check_pair_sizes;
use manydepth::checkpoint::{load_model, LoadOptions, Need};
use manydepth::geometry::point_cloud as cloud;
use manydepth::image::resize_bilinear;
use manydepth::to_vec;
use manydepth::{
    DepthRange, DepthStream, DeviceSpec, Intrinsics, ManyDepth, Mode, StreamOptions, Tensor,
};
use manydepth_io::colour::colorize_disparity;
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::PyList;
use pyo3::IntoPyObjectExt;

mod args;
mod errors;
use args::{intrinsics_arg, memory_for, mode_arg, pixels_fit, resize_arg, Frame};
use errors::{py_error, without_gil};

/// One sample of a prediction, read back from the device: each map once.
struct Maps {
    mode: Mode,
    disparity: Vec<f32>,
    depth: Vec<f32>,
    size: (usize, usize),
    pose: Option<Vec<f32>>,
    lowest_cost: Vec<f32>,
    cost_size: (usize, usize),
    /// The prediction gives one disparity everywhere (a collapsed or broken network).
    constant: bool,
}

impl Maps {
    /// Each sample of `prediction`, its maps resized to `resize_to` (height, width) if given.
    fn all(prediction: &manydepth::Prediction, resize_to: Option<(usize, usize)>) -> Vec<Self> {
        let constant = prediction.is_constant();
        let [batch, ..] = prediction.disp[0].dims();
        (0..batch)
            .map(|b| Maps::of(prediction, b, resize_to, constant))
            .collect()
    }

    /// Sample `b` of `prediction`, resized to `resize_to` if given.
    fn of(
        prediction: &manydepth::Prediction,
        b: usize,
        resize_to: Option<(usize, usize)>,
        constant: bool,
    ) -> Self {
        let disp = prediction.disp[0].clone().narrow(0, b, 1);
        let disp = match resize_to {
            Some((h, w)) => resize_bilinear(disp, h, w),
            None => disp,
        };
        let [_, _, h, w] = disp.dims();
        let (_, depth) = DepthRange::OUTPUT.disp_to_depth(disp.clone());
        let lowest = prediction.matching.lowest_cost.clone().narrow(0, b, 1);
        let [_, ch, cw] = lowest.dims();
        Maps {
            mode: prediction.mode,
            disparity: to_vec(disp),
            depth: to_vec(depth),
            size: (h, w),
            pose: prediction
                .pose
                .as_ref()
                .map(|p| to_vec(p.cam_t_cam.clone().narrow(0, b, 1))),
            lowest_cost: to_vec(lowest),
            cost_size: (ch, cw),
            constant,
        }
    }

    /// The maps as numpy arrays; a RuntimeWarning where the disparity is constant (which a
    /// warnings filter may turn into the exception).
    fn into_py(self, py: Python<'_>) -> PyResult<Prediction> {
        if self.constant {
            PyErr::warn(
                py,
                &py.get_type::<pyo3::exceptions::PyRuntimeWarning>(),
                c"the model predicts one disparity over the whole frame: a collapsed or broken \
                  network, whose depth says nothing about the scene",
                1,
            )?;
        }
        let array = |values: Vec<f32>, (h, w): (usize, usize)| {
            Array2::from_shape_vec((h, w), values)
                .expect("one value per pixel")
                .into_pyarray(py)
                .unbind()
        };
        Ok(Prediction {
            mode: self.mode,
            disparity: array(self.disparity, self.size),
            depth: array(self.depth, self.size),
            pose: self.pose.map(|p| array(p, (4, 4))),
            lowest_cost: array(self.lowest_cost, self.cost_size),
        })
    }
}

/// One prediction: float32 maps at the network's resolution (or `resize_to`).
#[pyclass(frozen, module = "manydepth_rs")]
pub struct Prediction {
    mode: Mode,
    disparity: Py<PyArray2<f32>>,
    depth: Py<PyArray2<f32>>,
    pose: Option<Py<PyArray2<f32>>>,
    lowest_cost: Py<PyArray2<f32>>,
}

#[pymethods]
impl Prediction {
    /// The sigmoid disparity (H, W) in [0, 1], as the published code's `disp0`.
    #[getter]
    fn disparity(&self, py: Python<'_>) -> Py<PyArray2<f32>> {
        self.disparity.clone_ref(py)
    }

    /// Depth (H, W) in [0.1, 100], network units (scale it for metres).
    #[getter]
    fn depth(&self, py: Python<'_>) -> Py<PyArray2<f32>> {
        self.depth.clone_ref(py)
    }

    /// The estimated 4x4 transform from the current camera into the previous one (None in
    /// mono mode).
    #[getter]
    fn pose(&self, py: Python<'_>) -> Option<Py<PyArray2<f32>>> {
        self.pose.as_ref().map(|p| p.clone_ref(py))
    }

    /// The disparity of each pixel's lowest-cost depth plane (H/4, W/4).
    #[getter]
    fn lowest_cost(&self, py: Python<'_>) -> Py<PyArray2<f32>> {
        self.lowest_cost.clone_ref(py)
    }

    /// The mode the cost volume was built in: "multi", "mono" or "static".
    #[getter]
    fn mode(&self) -> &'static str {
        self.mode.into()
    }

    fn __repr__(&self, py: Python<'_>) -> String {
        let shape = self.disparity.bind(py).shape().to_vec();
        let mode: &str = self.mode.into();
        format!("Prediction(mode={mode:?}, shape={shape:?})")
    }
}

/// A ManyDepth model: the multi-frame depth network, the pose network and, where the folder has
/// them, the single-frame teacher.
#[pyclass(frozen, module = "manydepth_rs")]
pub struct Model {
    inner: Arc<ManyDepth>,
    device: String,
}

#[pymethods]
impl Model {
    /// Loads a model folder: the official `.pth` files (encoder.pth, depth.pth, pose_encoder.pth,
    /// pose.pth) or this project's safetensors; a folder without the pose network predicts in
    /// mono mode only. `teacher`: also load the single-frame teacher (mono_encoder.pth,
    /// mono_depth.pth). `device`: "cpu", "cuda[:N]", "wgpu[:N]" or "vulkan" (GPU backends need
    /// their cargo feature when the module is built).
    #[staticmethod]
    #[pyo3(signature = (path, device = "cpu", teacher = false))]
    fn load(py: Python<'_>, path: PathBuf, device: &str, teacher: bool) -> PyResult<Model> {
        let spec: DeviceSpec = device
            .parse()
            .map_err(|e: manydepth::DeviceError| py_error(py, e.into()))?;
        let options = LoadOptions {
            teacher: match teacher {
                true => Need::Required,
                false => Need::Skip,
            },
            pose: Need::IfPresent,
            ..LoadOptions::default()
        };
        let model = without_gil(py, || {
            let device = spec.open()?;
            load_model(&path, options, &device)
        })?;
        Ok(Model {
            inner: Arc::new(model),
            device: spec.to_string(),
        })
    }

    /// Input height in pixels.
    #[getter]
    fn height(&self) -> usize {
        self.inner.config().height
    }

    /// Input width in pixels.
    #[getter]
    fn width(&self) -> usize {
        self.inner.config().width
    }

    /// ResNet depth of the encoders (18, 34, 50, 101 or 152).
    #[getter]
    fn num_layers(&self) -> usize {
        self.inner.config().resnet.layers()
    }

    /// Planes of the cost volume.
    #[getter]
    fn num_depth_bins(&self) -> usize {
        self.inner.config().num_depth_bins
    }

    /// The learned depth of the cost volume's nearest plane.
    #[getter]
    fn min_depth_bin(&self) -> f64 {
        self.inner.config().bins.min
    }

    /// The learned depth of its farthest plane.
    #[getter]
    fn max_depth_bin(&self) -> f64 {
        self.inner.config().bins.max
    }

    /// Whether the single-frame teacher was loaded (`Model.load(..., teacher=True)`).
    #[getter]
    fn has_teacher(&self) -> bool {
        self.inner.teacher().is_some()
    }

    /// The device the networks run on.
    #[getter]
    fn device(&self) -> &str {
        &self.device
    }

    /// Depth for `target` (an HxWx3 uint8 array of any size, resized as the published demo
    /// does, or an image path), matched against `source`, the frame before it, in `mode`
    /// ("multi", "mono" or "static"; without a source, mono unless static is asked for).
    /// `intrinsics`: the published 3x3 matrix normalised by width and height. A list of
    /// targets (and of sources) predicts them as one batch and returns a list.
    #[pyo3(signature = (target, source = None, *, intrinsics, mode = None, resize_to = None))]
    fn predict(
        &self,
        py: Python<'_>,
        target: &Bound<'_, PyAny>,
        source: Option<&Bound<'_, PyAny>>,
        intrinsics: &Bound<'_, PyAny>,
        mode: Option<&str>,
        resize_to: Option<(usize, usize)>,
    ) -> PyResult<Py<PyAny>> {
        let k = intrinsics_arg(py, intrinsics)?;
        let resize_to = resize_arg(resize_to)?;
        let batched = target.is_instance_of::<PyList>();
        let frames = |obj: &Bound<'_, PyAny>, what: &str| -> PyResult<Vec<Frame>> {
            match batched {
                true => obj
                    .cast::<PyList>()
                    .map_err(|_| PyTypeError::new_err(format!("{what}: a list, as the target is")))?
                    .iter()
                    .enumerate()
                    .map(|(i, f)| Frame::extract(&f, &format!("{what}[{i}]")))
                    .collect(),
                false => Ok(vec![Frame::extract(obj, what)?]),
            }
        };
        if batched {
            // A batch's networks hold every frame's activations at once.
            let n = target.len()?;
            let c = self.inner.config();
            let per_frame = manydepth::inference_memory(c.width, c.height, c.num_depth_bins, 1);
            memory_for(&format!("a batch of {n} frames"), per_frame * n as u64)?;
        }
        let targets = frames(target, "target")?;
        if targets.is_empty() {
            return Err(errors::input_shape("target: an empty list".into()));
        }
        let sources = source.map(|s| frames(s, "source")).transpose()?;
        if let Some(s) = &sources {
            if s.len() != targets.len() {
                return Err(errors::input_shape(format!(
                    "source: {} frames for {} targets",
                    s.len(),
                    targets.len()
                )));
            }
        }
        let mode = match (mode, &sources) {
            (Some(m), _) => mode_arg(m)?,
            (None, Some(_)) => Mode::Multi,
            (None, None) => Mode::Mono,
        };
        let model = self.inner.clone();
        let maps = without_gil(py, move || {
            predict_batch(&model, targets, sources, &k, mode, resize_to)
        })?;
        let predictions: Vec<Prediction> = maps
            .into_iter()
            .map(|m| m.into_py(py))
            .collect::<PyResult<_>>()?;
        match batched {
            true => predictions.into_py_any(py),
            false => predictions
                .into_iter()
                .next()
                .expect("one target")
                .into_py_any(py),
        }
    }

    /// An online stream over the frames of one camera: each pushed frame is matched against
    /// the one `stride` frames before it, whose features the stream kept.
    #[pyo3(signature = (intrinsics, stride = 1, matching_frames = 1))]
    fn stream(
        &self,
        py: Python<'_>,
        intrinsics: &Bound<'_, PyAny>,
        stride: usize,
        matching_frames: usize,
    ) -> PyResult<Stream> {
        let k = intrinsics_arg(py, intrinsics)?;
        let options = StreamOptions {
            matching_frames,
            stride,
        };
        options.validate().map_err(|e| py_error(py, e))?;
        let stream =
            DepthStream::new(self.inner.clone(), &k, options).map_err(|e| py_error(py, e))?;
        Ok(Stream {
            inner: Box::new(Mutex::new(stream)),
        })
    }

    fn __repr__(&self) -> String {
        let c = self.inner.config();
        format!(
            "Model(ResNet-{}, {}x{}, {} depth bins {:.3}-{:.3}, device={:?})",
            c.resnet.layers(),
            c.width,
            c.height,
            c.num_depth_bins,
            c.bins.min,
            c.bins.max,
            self.device
        )
    }
}

/// The frames of one batch through the inference core.
fn predict_batch(
    model: &ManyDepth,
    targets: Vec<Frame>,
    sources: Option<Vec<Frame>>,
    k: &Intrinsics,
    mode: Mode,
    resize_to: Option<(usize, usize)>,
) -> manydepth::Result<Vec<Maps>> {
    let targets: Vec<RgbImage> = targets
        .into_iter()
        .map(Frame::image)
        .collect::<Result<_, _>>()?;
    let sources: Option<Vec<RgbImage>> = sources
        .map(|s| s.into_iter().map(Frame::image).collect())
        .transpose()?;
    if let Some(sources) = &sources {
        for (s, t) in sources.iter().zip(&targets) {
            check_pair_sizes(s.dimensions(), t.dimensions())?;
        }
    }
    let stack =
        |images: &[RgbImage]| Tensor::cat(images.iter().map(|i| model.prepare(i)).collect(), 0);
    let batch = targets.len();
    let prediction = model.predict_tensors(
        stack(&targets),
        sources.as_deref().map(stack),
        &model.matching_intrinsics(k, batch)?,
        mode,
    )?;
    Ok(Maps::all(&prediction, resize_to))
}

/// Online depth for a video (see `Model.stream`).
#[pyclass(frozen, module = "manydepth_rs")]
pub struct Stream {
    // Boxed: the stream holds over-aligned tensor data, which the Python object's own memory
    // (aligned for C types only) cannot hold in place.
    inner: Box<Mutex<DepthStream<Arc<ManyDepth>>>>,
}

#[pymethods]
impl Stream {
    /// Predicts the next frame (an HxWx3 uint8 array or an image path); `mode` overrides
    /// multi-frame matching for this frame. The first frame, and the first after `reset()`,
    /// are predicted in mono mode.
    #[pyo3(signature = (frame, mode = None, resize_to = None))]
    fn push(
        &self,
        py: Python<'_>,
        frame: &Bound<'_, PyAny>,
        mode: Option<&str>,
        resize_to: Option<(usize, usize)>,
    ) -> PyResult<Prediction> {
        let frame = Frame::extract(frame, "frame")?;
        let mode = mode.map(mode_arg).transpose()?;
        let resize_to = resize_arg(resize_to)?;
        let maps = without_gil(py, || {
            let image = frame.image()?;
            let mut stream = self
                .inner
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner());
            let prediction = stream.push_image(&image, mode)?;
            Ok(Maps::all(&prediction, resize_to).remove(0))
        })?;
        maps.into_py(py)
    }

    /// Forgets the past (a cut in the video): the next frame is predicted in mono mode.
    fn reset(&self) {
        self.inner
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .reset();
    }
}

/// The colours `manydepth infer` writes for a disparity map (magma from its minimum to its 95th
/// percentile), as an (H, W, 3) uint8 array.
#[pyfunction]
fn colorize<'py>(
    py: Python<'py>,
    disparity: PyReadonlyArray2<'py, f32>,
) -> PyResult<Bound<'py, PyArray3<u8>>> {
    let [h, w] = [disparity.shape()[0], disparity.shape()[1]];
    let (Ok(h32), Ok(w32)) = (u32::try_from(h), u32::try_from(w)) else {
        return Err(errors::input_shape("disparity: too large".into()));
    };
    // The values, their sorted copy for the percentile, the image and the array returned.
    pixels_fit("disparity", w, h, 4 + 4 + 3 + 3)?;
    let values: Vec<f32> = disparity.as_array().iter().copied().collect();
    let image = py.detach(|| colorize_disparity(&values, w32, h32));
    Ok(Array3::from_shape_vec((h, w, 3), image.into_raw())
        .expect("three values per pixel")
        .into_pyarray(py))
}

/// The camera points (N, 3), float32, of the pixels of an (H, W) depth map with depth in
/// (0, max_depth], back-projected with the normalised intrinsics (x right, y down, z forward).
#[pyfunction]
#[pyo3(signature = (depth, intrinsics, max_depth = f64::INFINITY))]
fn point_cloud<'py>(
    py: Python<'py>,
    depth: PyReadonlyArray2<'py, f32>,
    intrinsics: &Bound<'py, PyAny>,
    max_depth: f64,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let k = intrinsics_arg(py, intrinsics)?;
    if max_depth.is_nan() || max_depth <= 0.0 {
        return Err(errors::invalid_value(format!(
            "max_depth: must be positive, got {max_depth}"
        )));
    }
    let [h, w] = [depth.shape()[0], depth.shape()[1]];
    // The values, each point with its pixel, the flat copy and the array returned.
    pixels_fit("depth", w, h, 4 + 20 + 12 + 12)?;
    let values: Vec<f32> = depth.as_array().iter().copied().collect();
    let points = py.detach(|| cloud(&values, w, &k.pinhole(w, h), max_depth));
    let flat: Vec<f32> = points.into_iter().flat_map(|(_, p)| p).collect();
    let n = flat.len() / 3;
    Ok(Array2::from_shape_vec((n, 3), flat)
        .expect("three coordinates per point")
        .into_pyarray(py))
}

/// ManyDepth (Watson et al., CVPR 2021): self-supervised multi-frame monocular depth, from
/// Rust, without PyTorch. Loads the authors' checkpoints and gives their depth.
#[pymodule]
fn manydepth_rs(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_class::<Prediction>()?;
    m.add_class::<Stream>()?;
    m.add_function(wrap_pyfunction!(colorize, m)?)?;
    m.add_function(wrap_pyfunction!(point_cloud, m)?)?;
    errors::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
