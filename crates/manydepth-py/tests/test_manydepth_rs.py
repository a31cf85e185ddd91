"""The Python module against the published code's outputs in ../shared/reference, against
`manydepth video`, and on bad input. Run from the repository root: pytest crates/manydepth-py.
Without ../shared the tests say so and skip, or fail under CI=true."""

import json
import os
import shutil
import subprocess
import threading

import numpy as np
import pytest

import manydepth_rs

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))
SHARED = os.path.join(ROOT, "..", "shared")
DEMO = os.path.join(ROOT, "assets")
WEIGHTS = os.path.join(SHARED, "reference", "weights")
INFER = os.path.join(SHARED, "reference", "infer")
ODOMETRY = os.path.join(SHARED, "data", "samples", "kitti_odometry_06")


def need_shared():
    if not os.path.isdir(SHARED):
        if os.environ.get("CI") == "true":
            pytest.fail(f"{SHARED} is missing (CI must have it)")
        pytest.skip(f"{SHARED} is missing")


@pytest.fixture(scope="module")
def model():
    need_shared()
    return manydepth_rs.Model.load(WEIGHTS)


@pytest.fixture(scope="module")
def K():
    need_shared()
    with open(os.path.join(DEMO, "test_sequence_intrinsics.json")) as f:
        return json.load(f)


def demo(name):
    return os.path.join(DEMO, f"test_sequence_{name}.jpg")


def reference(mode):
    return np.load(os.path.join(INFER, mode, "disp0.npy"))[0, 0]


# The Rust tests' end-to-end tolerance: decoding and resizing the JPEGs included.
TOLERANCE = 2e-3


@pytest.mark.parametrize("mode", ["multi", "mono", "static"])
def test_the_demo_pair_gives_the_published_disparity(model, K, mode):
    pred = model.predict(demo("target"), demo("source"), intrinsics=K, mode=mode)
    assert pred.mode == mode
    assert pred.disparity.shape == (192, 640) and pred.disparity.dtype == np.float32
    assert np.abs(pred.disparity - reference(mode)).max() < TOLERANCE
    assert pred.lowest_cost.shape == (48, 160)
    assert (pred.pose is None) == (mode == "mono")


def published_input(name):
    """The published code's network input (1, 3, 192, 640) in [0, 1], as the uint8 frame it was."""
    x = np.load(os.path.join(INFER, f"{name}.npy"))[0]
    return np.ascontiguousarray(np.round(x.transpose(1, 2, 0) * 255).astype(np.uint8))


def test_arrays_in_give_the_published_disparity_and_pose(model, K):
    # The published inputs themselves, at the network's size: no decoding or resizing
    # differences, so the Rust parity tolerance holds.
    target, source = published_input("target"), published_input("source")
    pred = model.predict(target, source, intrinsics=np.asarray(K))
    assert np.abs(pred.disparity - reference("multi")).max() < 1e-4
    published = np.load(os.path.join(INFER, "cam_T_cam.npy"))[0]
    assert np.abs(pred.pose - published).max() < 1e-5
    # A non-contiguous view of the same pixels gives the same depth.
    flipped_twice = target[:, ::-1][:, ::-1]
    again = model.predict(flipped_twice, source, intrinsics=K)
    np.testing.assert_array_equal(again.disparity, pred.disparity)


def test_a_batch_equals_its_frames_one_by_one(model, K):
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (96, 320, 3), dtype=np.uint8) for _ in range(3)]
    batch = model.predict(frames[1:], frames[:-1], intrinsics=K)
    assert isinstance(batch, list) and len(batch) == 2
    for i, pred in enumerate(batch):
        one = model.predict(frames[i + 1], frames[i], intrinsics=K)
        assert np.abs(pred.disparity - one.disparity).max() < 1e-4


def test_resize_to_gives_the_inputs_size(model, K):
    pred = model.predict(demo("target"), intrinsics=K, resize_to=(375, 1242))
    assert pred.mode == "mono"
    assert pred.disparity.shape == (375, 1242) and pred.depth.shape == (375, 1242)
    assert np.all((pred.depth >= 0.1 - 1e-4) & (pred.depth <= 100 + 1e-3))


def test_the_stream_equals_manydepth_video(model, K, tmp_path):
    binary = os.environ.get("MANYDEPTH_BIN") or next(
        (p for p in (os.path.join(ROOT, "target", d, "manydepth") for d in ("debug", "release")) if os.path.exists(p)),
        None,
    )
    if binary is None:
        if os.environ.get("CI") == "true":
            pytest.fail("no manydepth binary in target/ (build the workspace first)")
        pytest.skip("no manydepth binary in target/ (set MANYDEPTH_BIN)")
    frames = sorted(os.path.join(ODOMETRY, n) for n in os.listdir(ODOMETRY) if n.endswith(".png"))
    folder = tmp_path / "frames"
    folder.mkdir()
    for f in frames:
        shutil.copy(f, folder)
    k_file = os.path.join(DEMO, "test_sequence_intrinsics.json")
    out = tmp_path / "out"
    subprocess.run(
        [binary, "video", "--model", WEIGHTS, "--input", str(folder), "--intrinsics", k_file, "--out", str(out)],
        check=True,
        capture_output=True,
    )
    stream = model.stream(K)
    for i, f in enumerate(frames):
        pred = stream.push(f)
        assert pred.mode == ("mono" if i == 0 else "multi")
        stem = os.path.splitext(os.path.basename(f))[0]
        theirs = np.load(out / f"{stem}_disp.npy")[0, 0]
        assert np.abs(pred.disparity - theirs).max() < 1e-5
    stream.reset()
    assert stream.push(frames[0]).mode == "mono"


def test_colours_and_point_clouds(model, K):
    pred = model.predict(demo("target"), intrinsics=K)
    colours = manydepth_rs.colorize(pred.disparity)
    assert colours.shape == (192, 640, 3) and colours.dtype == np.uint8
    points = manydepth_rs.point_cloud(pred.depth, K)
    assert points.shape == (192 * 640, 3) and points.dtype == np.float32
    np.testing.assert_allclose(points[:, 2], pred.depth.reshape(-1), rtol=1e-6)
    near = manydepth_rs.point_cloud(pred.depth, K, max_depth=float(np.median(pred.depth)))
    assert 0 < len(near) < len(points)


def test_properties(model):
    assert (model.height, model.width, model.num_layers, model.num_depth_bins) == (192, 640, 18, 96)
    assert abs(model.min_depth_bin - 0.75) < 1e-6 and abs(model.max_depth_bin - 23.5) < 1e-6
    assert not model.has_teacher and model.device == "cpu"
    assert manydepth_rs.Model.load(WEIGHTS, teacher=True).has_teacher
    with pytest.raises(AttributeError):
        model.height = 10


def test_threads_share_a_model(model, K):
    frame = np.full((96, 320, 3), 128, np.uint8)
    expected = model.predict(frame, frame, intrinsics=K).disparity
    results = [None] * 4

    def work(i):
        results[i] = model.predict(frame, frame, intrinsics=K).disparity

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        np.testing.assert_array_equal(r, expected)


def test_bad_input_raises_the_right_exception_naming_the_file_or_argument(model, K, tmp_path):
    frame = np.zeros((96, 320, 3), np.uint8)
    with pytest.raises(TypeError, match="target"):
        model.predict(frame.astype(np.float32), intrinsics=K)
    with pytest.raises(manydepth_rs.InputShapeError, match="target"):
        model.predict(np.zeros((96, 320), np.uint8), intrinsics=K)
    with pytest.raises(manydepth_rs.InputShapeError, match="target"):
        model.predict(np.zeros((96, 320, 4), np.uint8), intrinsics=K)
    with pytest.raises(TypeError, match="target"):
        model.predict(42, intrinsics=K)
    with pytest.raises(manydepth_rs.InvalidValueError, match="mode"):
        model.predict(frame, intrinsics=K, mode="fast")
    with pytest.raises(TypeError, match="intrinsics"):
        model.predict(frame, intrinsics="K.json")
    with pytest.raises(manydepth_rs.IntrinsicsError, match="intrinsics"):
        model.predict(frame, intrinsics=[[1, 0], [0, 1]])
    with pytest.raises(manydepth_rs.IntrinsicsError):
        model.predict(frame, intrinsics=np.zeros((3, 3)))
    with pytest.raises(manydepth_rs.InputShapeError):
        model.predict(frame, np.zeros((50, 100, 3), np.uint8), intrinsics=K)
    with pytest.raises(manydepth_rs.InputShapeError):
        model.predict(frame, intrinsics=K, mode="multi")
    with pytest.raises(manydepth_rs.InputShapeError, match="source"):
        model.predict([frame, frame], [frame], intrinsics=K)
    with pytest.raises(manydepth_rs.InvalidValueError, match="resize_to"):
        model.predict(frame, intrinsics=K, resize_to=(0, 10))
    missing = tmp_path / "missing.png"
    with pytest.raises(manydepth_rs.ImageError) as e:
        model.predict(str(missing), intrinsics=K)
    assert e.value.path == str(missing) and "not found" in e.value.problem
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(open(demo("target"), "rb").read()[:2000])
    with pytest.raises(manydepth_rs.ImageError) as e:
        model.predict(broken, intrinsics=K)
    assert e.value.path == str(broken)
    with pytest.raises(manydepth_rs.CheckpointError) as e:
        manydepth_rs.Model.load(tmp_path)
    assert isinstance(e.value, manydepth_rs.ManyDepthError) and e.value.path is not None
    with pytest.raises(manydepth_rs.DeviceError):
        manydepth_rs.Model.load(WEIGHTS, device="tpu")
    with pytest.raises(ValueError, match="stride"):
        model.stream(K, stride=0)
    with pytest.raises(manydepth_rs.InvalidValueError, match="max_depth"):
        manydepth_rs.point_cloud(np.ones((4, 4), np.float32), K, max_depth=-1)


def test_no_file_handle_is_left_open(model, K, tmp_path):
    def open_files():
        return len(os.listdir("/proc/self/fd"))

    if not os.path.isdir("/proc/self/fd"):
        pytest.skip("no /proc on this system")
    model.predict(demo("target"), demo("source"), intrinsics=K)
    before = open_files()
    for _ in range(5):
        model.predict(demo("target"), demo("source"), intrinsics=K)
        with pytest.raises(manydepth_rs.ImageError):
            model.predict(str(tmp_path / "none.png"), intrinsics=K)
        manydepth_rs.Model.load(WEIGHTS)
    assert open_files() <= before


def test_arrays_of_any_layout_are_read_in_their_logical_order(model, K):
    rng = np.random.default_rng(1)
    frame = rng.integers(0, 256, (96, 320, 3), dtype=np.uint8)
    expected = model.predict(frame, intrinsics=K).disparity
    fortran = np.asfortranarray(frame)
    assert not fortran.flags.c_contiguous
    np.testing.assert_array_equal(model.predict(fortran, intrinsics=K).disparity, expected)
    transposed = np.ascontiguousarray(frame.transpose(1, 0, 2)).transpose(1, 0, 2)
    np.testing.assert_array_equal(model.predict(transposed, intrinsics=K).disparity, expected)


def test_frames_the_cli_refuses_are_refused_here_too(model, K):
    for shape in [(1, 1, 3), (5000, 1, 3), (8, 640, 3)]:
        with pytest.raises(ValueError, match="too small"):
            model.predict(np.zeros(shape, np.uint8), intrinsics=K)
    stream = model.stream(K)
    stream.push(np.zeros((96, 320, 3), np.uint8))
    with pytest.raises(manydepth_rs.InputShapeError):
        stream.push(np.zeros((200, 320, 3), np.uint8))
    for bad in [np.asarray(K, dtype=complex), np.ones((3, 3), bool), [[True, 0, 0.5], [0, 1, 0.5], [0, 0, 1]]]:
        with pytest.raises(TypeError, match="intrinsics"):
            model.predict(np.zeros((96, 320, 3), np.uint8), intrinsics=bad)


def test_what_would_not_fit_in_memory_raises_memory_error_before_allocating(model, K):
    # A broadcast view costs numpy nothing; its copy and prediction would need hundreds of GB.
    huge = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (100_000, 100_000, 3))
    with pytest.raises(MemoryError):
        model.predict(huge, intrinsics=K)
    # More pixels than a 64-bit count of bytes holds.
    with pytest.raises(MemoryError):
        model.predict(np.broadcast_to(huge[:1, :1], (10**9, 10**9, 3)), intrinsics=K)
    maps = np.broadcast_to(np.float32(1), (100_000, 100_000))
    with pytest.raises(MemoryError):
        manydepth_rs.colorize(maps)
    with pytest.raises(MemoryError):
        manydepth_rs.point_cloud(maps, K)
