"""Online depth for a folder of frames or a video: python examples/video.py MODEL INPUT K.json

INPUT is a folder of images (sorted by name) or, with OpenCV installed (pip install
opencv-python), a video file or a camera index. Depth colour maps are written to --out, or
shown in a window with --show (OpenCV)."""

import argparse
import json
import os
import sys
from typing import Iterator, Tuple, Union

import numpy as np
import numpy.typing as npt

import manydepth_rs


def frames_of(source: str) -> Iterator[Tuple[str, Union[str, npt.NDArray[np.uint8]]]]:
    """Frames as HxWx3 uint8 RGB arrays or paths, in order."""
    if os.path.isdir(source):
        names = sorted(n for n in os.listdir(source) if n.lower().endswith((".png", ".jpg", ".jpeg")))
        for name in names:
            yield name, os.path.join(source, name)
        return
    try:
        import cv2  # type: ignore[import-not-found]
    except ImportError:
        sys.exit(f"{source}: not a folder; reading video needs OpenCV (pip install opencv-python)")
    capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
    index = 0
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        yield f"{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        index += 1


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("model")
    p.add_argument("input")
    p.add_argument("intrinsics")
    p.add_argument("--stride", type=int, default=1, help="match each frame with the one N before")
    p.add_argument("--out", default="video_python")
    p.add_argument("--show", action="store_true", help="show the depth in a window (OpenCV)")
    p.add_argument("--device", default="cpu")
    args = p.parse_args()

    model = manydepth_rs.Model.load(args.model, device=args.device)
    with open(args.intrinsics) as f:
        stream = model.stream(json.load(f), stride=args.stride)
    os.makedirs(args.out, exist_ok=True)
    for name, frame in frames_of(args.input):
        pred = stream.push(frame)
        colours = manydepth_rs.colorize(pred.disparity)
        if args.show:
            import cv2  # (mypy reports a missing cv2 once, above)

            cv2.imshow("manydepth_rs", cv2.cvtColor(colours, cv2.COLOR_RGB2BGR))
            if cv2.waitKey(1) == 27:
                break
        else:
            from predict import write_png  # the sibling example

            stem = os.path.splitext(os.path.basename(name))[0]
            write_png(os.path.join(args.out, f"{stem}_disp.png"), colours)
        print(f"{name}: {pred.mode}, depth {pred.depth.min():.2f}-{pred.depth.max():.2f}")


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    main()
