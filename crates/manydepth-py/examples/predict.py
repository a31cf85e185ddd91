"""Depth for the published demo pair (or your own): python examples/predict.py [--model DIR|NAME] ...

Writes OUT/disp.npy (the sigmoid disparity at network resolution, as the published demo saves
it), OUT/depth.npy and OUT/disp.png (magma colours at the input's size)."""

import argparse
import json
import os
import struct
import zlib

import numpy as np
import numpy.typing as npt

import manydepth_rs

HERE = os.path.dirname(os.path.abspath(__file__))
DEMO = os.path.join(HERE, "..", "..", "..", "assets")


def write_png(path: str, rgb: npt.NDArray[np.uint8]) -> None:
    """A minimal RGB PNG writer, so that the example needs nothing but numpy."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", default="KITTI_MR_640_192", help="a model folder or an authors' model")
    p.add_argument("--target", default=os.path.join(DEMO, "test_sequence_target.jpg"))
    p.add_argument("--source", default=os.path.join(DEMO, "test_sequence_source.jpg"))
    p.add_argument("--intrinsics", default=os.path.join(DEMO, "test_sequence_intrinsics.json"))
    p.add_argument("--mode", default="multi", choices=["multi", "mono", "static"])
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="out_python")
    args = p.parse_args()

    model = manydepth_rs.Model.load(args.model, device=args.device)
    with open(args.intrinsics) as f:
        K = json.load(f)
    pred = model.predict(args.target, args.source, intrinsics=K, mode=args.mode)
    os.makedirs(args.out, exist_ok=True)
    np.save(os.path.join(args.out, "disp.npy"), pred.disparity[None, None])
    np.save(os.path.join(args.out, "depth.npy"), pred.depth[None, None])
    write_png(os.path.join(args.out, "disp.png"), manydepth_rs.colorize(pred.disparity))
    print(f"{model}: {pred.mode} depth {pred.depth.min():.2f}-{pred.depth.max():.2f}, written to {args.out}")


if __name__ == "__main__":
    main()
