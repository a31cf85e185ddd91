"""Where OpenVINO's time goes on the graph `manydepth export-onnx` writes: its per-layer
performance counters (PERF_COUNT) for the fastest of five requests, summed by the kind of
layer and by the kernel it ran, with the ten slowest layers.

Usage (the environment ../shared/bench/runtimes.sh makes):
  VENV/bin/python scripts/openvino_layers.py GRAPH.onnx REFERENCE_DIR INTRINSICS.json [THREADS [PRECISION]]
PRECISION (f32 or bf16) sets OpenVINO's INFERENCE_PRECISION_HINT; without it OpenVINO chooses (bf16
on CPUs with AVX-512 BF16 or AMX, which `runtimes.sh` then compares against our f32).
"""
import collections
import json
import sys
import time

import numpy as np
import openvino as ov

graph, ref, kjson = sys.argv[1:4]
threads = int(sys.argv[4]) if len(sys.argv) > 4 else 2
config = {"INFERENCE_NUM_THREADS": threads, "PERF_COUNT": True}
if len(sys.argv) > 5:
    config["INFERENCE_PRECISION_HINT"] = sys.argv[5]
K = np.eye(4, dtype=np.float32)
K[:3, :3] = np.array(json.load(open(kjson)), np.float32)
feed = {
    "target": np.load(f"{ref}/infer/target.npy"),
    "source": np.load(f"{ref}/infer/source.npy"),
    "K": K[None],
}
model = ov.Core().compile_model(graph, "CPU", config)
request = model.create_infer_request()
request.infer(feed)
best, layers = float("inf"), None
for _ in range(5):
    start = time.perf_counter()
    request.infer(feed)
    took = time.perf_counter() - start
    if took < best:
        best, layers = took, list(request.profiling_info)
ran = [p for p in layers if p.status == ov.ProfilingInfo.Status.EXECUTED]
ms = lambda p: p.real_time.total_seconds() * 1000
precision = model.get_property("INFERENCE_PRECISION_HINT")
print(f"{threads} threads, precision {precision}: fastest request {best * 1000:.1f} ms; "
      f"counted layers {sum(map(ms, ran)):.1f} ms")
for key, title in ((lambda p: p.node_type, "layer kind"), (lambda p: p.exec_type, "kernel")):
    sums, counts = collections.Counter(), collections.Counter()
    for p in ran:
        sums[key(p)] += ms(p)
        counts[key(p)] += 1
    print(f"\n| {title} | layers | ms |\n|---|---|---|")
    for name, total in sums.most_common(12):
        print(f"| {name} | {counts[name]} | {total:.1f} |")
print("\n| slowest layers | kind | kernel | ms |\n|---|---|---|---|")
for p in sorted(ran, key=ms, reverse=True)[:10]:
    print(f"| {p.node_name} | {p.node_type} | {p.exec_type} | {ms(p):.1f} |")
