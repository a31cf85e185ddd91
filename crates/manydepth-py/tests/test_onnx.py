"""The graphs `manydepth export-onnx` writes, in onnxruntime: checker-clean, the published
disparity on the demo pair, and the same depth as manydepth_rs."""

import json
import os
import subprocess

import numpy as np
import pytest

import manydepth_rs

from test_manydepth_rs import DEMO, INFER, ROOT, WEIGHTS, need_shared, published_input, reference

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")


def binary():
    found = os.environ.get("MANYDEPTH_BIN") or next(
        (p for p in (os.path.join(ROOT, "target", d, "manydepth") for d in ("debug", "release")) if os.path.exists(p)),
        None,
    )
    if found is None:
        if os.environ.get("CI") == "true":
            pytest.fail("no manydepth binary in target/ (build the workspace first)")
        pytest.skip("no manydepth binary in target/ (set MANYDEPTH_BIN)")
    return found


@pytest.fixture(scope="module")
def graphs(tmp_path_factory):
    need_shared()
    out = tmp_path_factory.mktemp("onnx")
    paths = {}
    for network in ("multi", "mono", "teacher"):
        path = out / f"{network}.onnx"
        subprocess.run(
            [binary(), "export-onnx", "--model", WEIGHTS, "--out", str(path), "--network", network, "--dynamic-batch"],
            check=True,
            capture_output=True,
        )
        paths[network] = str(path)
    return paths


def intrinsics_4x4():
    with open(os.path.join(DEMO, "test_sequence_intrinsics.json")) as f:
        k = np.eye(4, dtype=np.float32)
        k[:3, :3] = np.array(json.load(f), np.float32)
    return k[None]


def run(path, **inputs):
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(None, inputs)))


def test_the_graphs_pass_the_checker(graphs):
    for path in graphs.values():
        onnx.checker.check_model(onnx.load(path), full_check=True)


def test_onnxruntime_gives_the_published_disparity_on_the_demo_pair(graphs):
    target = np.load(os.path.join(INFER, "target.npy"))
    source = np.load(os.path.join(INFER, "source.npy"))
    out = run(graphs["multi"], target=target, source=source, K=intrinsics_4x4())
    assert set(out) == {"disparity", "depth", "pose", "lowest_cost"}
    assert np.abs(out["disparity"][0, 0] - reference("multi")).max() < 2e-3
    assert np.abs(out["pose"][0] - np.load(os.path.join(INFER, "cam_T_cam.npy"))[0]).max() < 1e-5
    mono = run(graphs["mono"], target=target)
    assert np.abs(mono["disparity"][0, 0] - reference("mono")).max() < 2e-3


def test_onnxruntime_agrees_with_manydepth_rs(graphs):
    model = manydepth_rs.Model.load(WEIGHTS)
    with open(os.path.join(DEMO, "test_sequence_intrinsics.json")) as f:
        K = json.load(f)
    target, source = published_input("target"), published_input("source")
    tensors = [np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32) / 255 for x in (target, source)]
    out = run(graphs["multi"], target=tensors[0], source=tensors[1], K=intrinsics_4x4())
    ours = model.predict(target, source, intrinsics=K)
    assert np.abs(out["disparity"][0, 0] - ours.disparity).max() <= 1e-4 * ours.disparity.max()
    assert np.abs(out["pose"][0] - ours.pose).max() < 1e-5
    # A batch of two gives each item what it gives alone.
    teacher = run(graphs["teacher"], target=np.concatenate([tensors[0], tensors[1]]))
    alone = run(graphs["teacher"], target=tensors[1])
    np.testing.assert_allclose(teacher["disparity"][1], alone["disparity"][0], atol=1e-5)
