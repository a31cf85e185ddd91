"""The photometric loss along the true motion of a synthetic data set (what `manydepth-lab synth`
or `experiment` writes): for N training samples (frames t-S, t, t+S), the true depth and the
true relative poses with their translations times alpha, the published loss's pieces (its SSIM,
0.85 SSIM + 0.15 L1, the minimum over the two sources, automasking against the unwarped
sources). How wide the basin around alpha = 1 is says from how far a pose network's translation
gets a gradient towards the truth. Runs on the published code's layers:

  PYTHONPATH=VENV/manydepth-src VENV/bin/python scripts/photometric_basin.py DATA STRIDE N [H W]

VENV: what ../shared/bench/setup_published.sh or scripts/make_reference.sh set up; H W default
to 64 192. Prints, per alpha, the mean minimum reprojection over all pixels, its mean over the
pixels automasking keeps, and their share. The sky (no ground truth) is put at 10 km."""
import json
import random
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from manydepth.layers import SSIM, BackprojectDepth, Project3D

ALPHAS = [0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0, 1.1, 1.2, 1.5, 2.0]
SKY = 1e4


def main():
    root, stride, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    h, w = (int(sys.argv[4]), int(sys.argv[5])) if len(sys.argv) > 5 else (64, 192)
    torch.set_num_threads(1)
    k3 = np.array(json.load(open(f"{root}/intrinsics.json")), np.float64)
    k = np.eye(4)
    k[:3, :3] = k3
    k[0] *= w
    k[1] *= h
    k_t = torch.from_numpy(k.astype(np.float32))[None]
    inv_k = torch.from_numpy(np.linalg.inv(k).astype(np.float32))[None]
    backproject, project, ssim = BackprojectDepth(1, h, w), Project3D(1, h, w), SSIM()

    def image(seq, i):
        path = f"{root}/{seq}/image_02/data/{i:010d}.png"
        pixels = Image.open(path).convert("RGB").resize((w, h), Image.LANCZOS)
        return torch.from_numpy(np.asarray(pixels, np.float32) / 255).permute(2, 0, 1)[None]

    def depth(seq, i):
        path = f"{root}/{seq}/proj_depth/groundtruth/image_02/{i:010d}.png"
        metres = np.asarray(Image.open(path), np.float32) / 256
        metres = np.asarray(Image.fromarray(metres).resize((w, h), Image.NEAREST))
        return torch.from_numpy(np.where(metres > 0, metres, SKY).astype(np.float32))[None, None]

    def poses(seq):
        rows = np.loadtxt(f"{root}/{seq}/poses.txt").reshape(-1, 3, 4)
        p = np.tile(np.eye(4), (len(rows), 1, 1))
        p[:, :3] = rows
        return p

    def reprojection(a, b):
        return 0.85 * ssim(a, b).mean(1, True) + 0.15 * (a - b).abs().mean(1, True)

    lines = [line.split() for line in open(f"{root}/splits/synth/train_files.txt")]
    random.seed(0)
    random.shuffle(lines)
    totals = {a: np.zeros(3) for a in ALPHAS}
    cameras, used = {}, 0
    for seq, index, _ in lines:
        i = int(index)
        camera = cameras.setdefault(seq, poses(seq))
        if i - stride < 0 or i + stride >= len(camera):
            continue
        target = image(seq, i)
        sources = {f: image(seq, i + f) for f in (-stride, stride)}
        identity = torch.cat([reprojection(s, target) for s in sources.values()], 1).min(1, True)[0]
        points = backproject(depth(seq, i), inv_k)
        for alpha in ALPHAS:
            errors = []
            for f, source in sources.items():
                t = np.linalg.inv(camera[i + f]) @ camera[i]
                t[:3, 3] *= alpha
                grid = project(points, k_t, torch.from_numpy(t.astype(np.float32))[None])
                warped = F.grid_sample(source, grid, padding_mode="border", align_corners=True)
                errors.append(reprojection(warped, target))
            best = torch.cat(errors, 1).min(1, True)[0]
            kept = (best < identity).float()
            totals[alpha] += [best.mean().item(), (best * kept).sum().item() / kept.sum().item(),
                              kept.mean().item()]
        used += 1
        if used >= n:
            break
    print(f"{used} samples, stride {stride}, {w}x{h}; alpha: mean minimum reprojection, "
          "its mean where automasking keeps it, the share kept")
    for alpha in ALPHAS:
        m = totals[alpha] / used
        print(f"{alpha:4.1f}  {m[0]:.4f}  {m[1]:.4f}  {m[2]:.3f}")


if __name__ == "__main__":
    main()
