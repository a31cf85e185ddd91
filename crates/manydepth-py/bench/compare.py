"""manydepth_rs against the published PyTorch networks and onnxruntime, in one process and
interleaved: multi-frame inference at WIDTHxHEIGHT (default 640x192), batch 1, the reference
weights. Peak memory of each is measured apart, each in a fresh child process.

Run in the environment of ../shared/bench/setup_published.sh with manydepth_rs (and
onnxruntime) installed in it:
  PYTHONPATH=$VENV/manydepth-src $VENV/bin/python crates/manydepth-py/bench/compare.py \
      WEIGHTS MODEL.onnx [ROUNDS] [WIDTHxHEIGHT]
MODEL.onnx: `manydepth export-onnx --model WEIGHTS --out MODEL.onnx`. THREADS (default 2) sets
every runtime's threads; MANYDEPTH_BIN (a release `manydepth`) adds `bench infer` to each round,
to measure what the Python call costs over the Rust prediction. Prints each round's per-round minimum, the medians, the ratios, and the
peak resident memory."""

import json
import os
import subprocess
import sys
import time
import types

import numpy as np

THREADS = int(os.environ.get("THREADS", "2"))
REPEATS = 3  # timed calls per implementation and round (after one warm-up in the first)


def published(weights, h, w):
    import torch

    sys.modules.setdefault("manydepth.datasets", types.ModuleType("manydepth.datasets"))
    from manydepth import networks
    from manydepth.layers import transformation_from_parameters

    torch.set_num_threads(THREADS)
    load = lambda name: torch.load(os.path.join(weights, f"{name}.pth"), map_location="cpu")
    enc_dict = load("encoder")
    enc = networks.ResnetEncoderMatching(18, False, input_height=h, input_width=w, adaptive_bins=True,
                                         min_depth_bin=float(enc_dict["min_depth_bin"]),
                                         max_depth_bin=float(enc_dict["max_depth_bin"]),
                                         depth_binning="linear", num_depth_bins=96)
    enc.load_state_dict({k: v for k, v in enc_dict.items() if k in enc.state_dict()})
    dec = networks.DepthDecoder(enc.num_ch_enc, range(4))
    dec.load_state_dict(load("depth"))
    pe = networks.ResnetEncoder(18, False, num_input_images=2)
    pe.load_state_dict(load("pose_encoder"))
    pd = networks.PoseDecoder(pe.num_ch_enc, 1, 2)
    pd.load_state_dict(load("pose"))
    for m in (enc, dec, pe, pd):
        m.eval()
    K = torch.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 0.58 * w / 4, 1.92 * h / 4, 0.5 * w / 4, 0.5 * h / 4
    invK = torch.linalg.pinv(K)
    lo, hi = float(enc_dict["min_depth_bin"]), float(enc_dict["max_depth_bin"])

    def run(target, source):
        t = torch.from_numpy(target).permute(2, 0, 1)[None].float() / 255
        s = torch.from_numpy(source).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            ax, tr = pd([pe(torch.cat([s, t], 1))])
            pose = transformation_from_parameters(ax[:, 0], tr[:, 0], invert=True)
            feats, _, _ = enc(t, s[:, None], pose[:, None], K[None], invK[None], min_depth_bin=lo, max_depth_bin=hi)
            return dec(feats)[("disp", 0)].numpy()

    return run


def ours(weights):
    import manydepth_rs

    model = manydepth_rs.Model.load(weights)
    K = [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]
    return lambda target, source: model.predict(target, source, intrinsics=K).disparity


def onnx(path):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = THREADS
    session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    K = np.eye(4, dtype=np.float32)[None]
    K[0, :3, :3] = [[0.58, 0, 0.5], [0, 1.92, 0.5], [0, 0, 1]]

    def run(target, source):
        t = (target.transpose(2, 0, 1)[None] / 255).astype(np.float32)
        s = (source.transpose(2, 0, 1)[None] / 255).astype(np.float32)
        return session.run(["disparity"], {"target": t, "source": s, "K": K})[0]

    return run


def make(name, weights, model_onnx, h, w):
    return {"published": lambda: published(weights, h, w), "manydepth_rs": lambda: ours(weights),
            "onnxruntime": lambda: onnx(model_onnx)}[name]()


def frames(h, w):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2)]


def peak_child(name, weights, model_onnx, h, w):
    """One implementation alone in a fresh process: its peak resident memory in GB."""
    code = (f"import sys; sys.argv = [''] ; sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r}); "
            f"import compare as c, resource; f = c.make({name!r}, {weights!r}, {model_onnx!r}, {h}, {w}); "
            f"t, s = c.frames({h}, {w}); [f(t, s) for _ in range(3)]; "
            f"print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1e6


def bench_infer(binary, w, h):
    """`manydepth bench infer`'s minimum for the whole multi-frame step, ms."""
    out = subprocess.run([binary, "bench", "infer", "--sizes", f"{w}x{h}", "--runs", str(REPEATS)],
                         capture_output=True, text=True, check=True).stdout
    line = next(l for l in out.splitlines() if "whole multi-frame" in l)
    return float(line.split()[3])


def main():
    weights, model_onnx = sys.argv[1], sys.argv[2]
    rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 5
    w, h = (int(v) for v in (sys.argv[4] if len(sys.argv) > 4 else "640x192").split("x"))
    names = ("published", "manydepth_rs", "onnxruntime")
    # Peak memory first, while this process is still small (a child inherits nothing of it).
    peaks = {n: peak_child(n, weights, model_onnx, h, w) for n in names}
    runners = {name: make(name, weights, model_onnx, h, w) for name in names}
    binary = os.environ.get("MANYDEPTH_BIN")
    target, source = frames(h, w)
    for run in runners.values():
        run(target, source)  # warm-up
    minima = {name: [] for name in runners}
    for r in range(rounds):
        for name, run in runners.items():
            times = []
            for _ in range(REPEATS):
                t0 = time.perf_counter()
                run(target, source)
                times.append(time.perf_counter() - t0)
            minima[name].append(min(times) * 1000)
        if binary:
            minima.setdefault("bench_infer", []).append(bench_infer(binary, w, h))
        print(f"round {r + 1}: " + ", ".join(f"{n} {m[-1]:.0f} ms" for n, m in minima.items()), flush=True)
    medians = {n: float(np.median(m)) for n, m in minima.items()}
    print(json.dumps({"size": f"{w}x{h}", "threads": THREADS, "median_of_round_minima_ms": medians,
                      "ratio_manydepth_rs_to_published": medians["manydepth_rs"] / medians["published"],
                      "ratio_onnxruntime_to_published": medians["onnxruntime"] / medians["published"],
                      "python_overhead_over_bench_infer": (medians["manydepth_rs"] / medians["bench_infer"] - 1)
                      if binary else None,
                      "peak_rss_gb": peaks}, indent=1))


if __name__ == "__main__":
    main()
