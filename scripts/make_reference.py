"""Makes a reference folder in the layout of ../shared/reference from the published ManyDepth
package (`manydepth` 1.0.0 with PyTorch, on the CPU): random weights in the official checkpoint
format drawn from a seed, the inputs, and every output the parity tests compare with.

Usage (in the environment scripts/make_reference.sh makes):
    python make_reference.py OUT [--seed N] [--assets DIR]

Inference (`infer/`) runs on the demo pair in the repository's assets/ at 640x192, in the three
modes `test_simple` knows (multi; mono: source and pose multiplied by 0; static: source replaced
by the target). The training step (`train/`) runs batch 2 at 320x96 on triplets made from the
same pair: item 0 is (source, target, the target enlarged by 4% about its centre, as a camera
moving on would see it); item 1 is item 0 mirrored left to right. ../shared/reference used KITTI
odometry frames there; what the parity tests check does not depend on the pictures.

The weights are random (7 levels per tensor, He-like scales, BatchNorm statistics that are not
0/1): they make every layer matter and predict nothing. Run the parity suite against the folder
with `MANYDEPTH_SHARED=DIR_ABOVE_OUT cargo test ...` (the folder must be named `reference`)."""
import argparse
import json
import os
import random
import sys
import types

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torchvision import transforms

sys.modules.setdefault("manydepth.datasets", types.ModuleType("manydepth.datasets"))
import manydepth.trainer as published_trainer  # noqa: E402
from manydepth import networks  # noqa: E402
from manydepth.layers import SSIM, BackprojectDepth, Project3D, disp_to_depth  # noqa: E402
from manydepth.layers import transformation_from_parameters  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
KITTI_K = [[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]]
TRACKERS = (0.6, 14.0)
BINS = (0.75, 23.5)


def save_npy(folder, name, value):
    os.makedirs(folder, exist_ok=True)
    if torch.is_tensor(value):
        value = value.detach().cpu().numpy()
    value = np.asarray(value)
    if value.dtype == np.bool_:
        value = value.astype(np.uint8)
    elif value.dtype != np.uint8:
        value = value.astype(np.float32)
    np.save(os.path.join(folder, name + ".npy"), value)


def randomise(module, rng):
    """Every trained parameter from 7 levels at a He-like scale; BatchNorm statistics off 0/1."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            # The matching encoder's pixel grid (BackprojectDepth's coordinates) is stored as
            # parameters that do not train: randomised, it warps to random pixels.
            if not p.requires_grad:
                continue
            levels = np.arange(-3, 4, dtype=np.float64) / 3.0
            if p.dim() > 1:
                fan_in = p[0].numel()
                scale = np.sqrt(2.0 / fan_in) * 1.5
                values = rng.choice(levels, size=p.shape) * scale
            elif name.endswith("weight"):  # BatchNorm's gamma
                values = 1.0 + 0.3 * rng.choice(levels, size=p.shape)
            else:
                values = 0.05 * rng.choice(levels, size=p.shape)
            p.copy_(torch.from_numpy(values.astype(np.float32)))
        for name, b in module.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.from_numpy((0.1 * rng.choice(np.arange(-3, 4), size=b.shape)).astype(np.float32)))
            elif name.endswith("running_var"):
                b.copy_(torch.from_numpy((1.0 + 0.2 * rng.choice(np.arange(-3, 4), size=b.shape)).astype(np.float32)))


def build(height, width, num_bins=96):
    models = {
        "encoder": networks.ResnetEncoderMatching(18, False, input_height=height, input_width=width,
                                                  adaptive_bins=True, min_depth_bin=0.1,
                                                  max_depth_bin=20.0, depth_binning="linear",
                                                  num_depth_bins=num_bins),
        "pose_encoder": networks.ResnetEncoder(18, False, num_input_images=2),
        "mono_encoder": networks.ResnetEncoder(18, False),
    }
    models["depth"] = networks.DepthDecoder(models["encoder"].num_ch_enc, range(4))
    models["mono_depth"] = networks.DepthDecoder(models["mono_encoder"].num_ch_enc, range(4))
    models["pose"] = networks.PoseDecoder(models["pose_encoder"].num_ch_enc, num_input_features=1,
                                          num_frames_to_predict_for=2)
    return models


def save_weights(models, folder, height, width):
    """The official files: each network's state_dict, the encoder with its size and bins."""
    os.makedirs(folder, exist_ok=True)
    for name, model in models.items():
        state = model.state_dict()
        if name == "encoder":
            state["height"], state["width"] = height, width
            state["min_depth_bin"], state["max_depth_bin"] = BINS
        torch.save(state, os.path.join(folder, name + ".pth"))


def load_image(path, width, height):
    return Image.open(path).convert("RGB").resize((width, height), Image.LANCZOS)


def to_tensor(image):
    return transforms.ToTensor()(image).unsqueeze(0)


def scaled_k(k3, width, height):
    k = np.eye(4)
    k[:3, :3] = np.array(k3)
    k[0, :] *= width
    k[1, :] *= height
    return k


def make_infer(models, out, assets):
    """What test_simple computes at 640x192, in every mode, with each intermediate."""
    folder = os.path.join(out, "infer")
    w, h = 640, 192
    target = to_tensor(load_image(os.path.join(assets, "test_sequence_target.jpg"), w, h))
    source = to_tensor(load_image(os.path.join(assets, "test_sequence_source.jpg"), w, h))
    k3 = json.load(open(os.path.join(assets, "test_sequence_intrinsics.json")))
    k = scaled_k(k3, w // 4, h // 4)
    K = torch.from_numpy(k).float()[None]
    invK = torch.from_numpy(np.linalg.pinv(k)).float()[None]
    for name, v in [("target", target), ("source", source), ("K_quarter", K), ("invK_quarter", invK)]:
        save_npy(folder, name, v)
    for m in models.values():
        m.eval()
    enc = models["encoder"]
    with torch.no_grad():
        pose_features = models["pose_encoder"](torch.cat([source, target], 1))
        axisangle, translation = models["pose"]([pose_features])
        pose = transformation_from_parameters(axisangle[:, 0], translation[:, 0], invert=True)
        save_npy(folder, "axisangle", axisangle)
        save_npy(folder, "translation", translation)
        save_npy(folder, "cam_T_cam", pose)
        save_npy(folder, "pose_encoder_features4", pose_features[4])
        enc.compute_depth_bins(*BINS)
        save_npy(folder, "depth_bins", enc.depth_bins)
        for mode, (lookup, p) in {"multi": (source, pose), "mono": (source * 0, pose * 0),
                                  "static": (target, pose)}.items():
            mode_dir = os.path.join(folder, mode)
            feats = enc.feature_extraction(target, return_all_feats=True)
            lookup_feats = enc.feature_extraction(lookup, return_all_feats=False)[:, None]
            cost, missing = enc.match_features(feats[-1], lookup_feats, p[:, None], K, invK)
            confidence = enc.compute_confidence_mask(cost * (1 - missing))
            shown = cost.clone()
            shown[shown == 0] = 100
            lowest = enc.indices_to_disparity(torch.min(shown, 1)[1])
            features, lowest_cost, confidence_mask = enc(target, lookup[:, None], p[:, None], K, invK,
                                                         min_depth_bin=BINS[0], max_depth_bin=BINS[1])
            assert torch.equal(lowest, lowest_cost) and torch.equal(confidence, confidence_mask)
            outputs = models["depth"](features)
            if mode != "mono":
                save_npy(mode_dir, "cost_volume", cost)
            save_npy(mode_dir, "missing_mask", missing.bool())
            save_npy(mode_dir, "confidence_mask", confidence_mask.bool())
            save_npy(mode_dir, "lowest_cost", lowest_cost)
            for i, f in enumerate(features):
                if i >= 2 or mode == "multi":
                    save_npy(mode_dir, f"features{i}", f)
            for s in range(4):
                save_npy(mode_dir, f"disp{s}", outputs[("disp", s)])
            save_npy(mode_dir, "depth0", disp_to_depth(outputs[("disp", 0)], 0.1, 100.0)[1])


def triplets(assets, width, height):
    """Frames -1, 0, 1 of the two items (see the module doc), as PIL images at full size."""
    source = Image.open(os.path.join(assets, "test_sequence_source.jpg")).convert("RGB")
    target = Image.open(os.path.join(assets, "test_sequence_target.jpg")).convert("RGB")
    w, h = target.size
    dx, dy = round(w * 0.02), round(h * 0.02)
    ahead = target.crop((dx, dy, w - dx, h - dy)).resize((w, h), Image.LANCZOS)
    item = [source, target, ahead]
    mirrored = [im.transpose(Image.FLIP_LEFT_RIGHT) for im in item]
    return [item, mirrored]


def trainer_for(models, width, height, batch):
    """The published Trainer's step methods on these networks (as published_synth.py does)."""
    opt = types.SimpleNamespace(scales=[0, 1, 2, 3], frame_ids=[0, -1, 1], height=height, width=width,
                                min_depth=0.1, max_depth=100.0, disparity_smoothness=1e-3,
                                disable_automasking=False, avg_reprojection=False, no_ssim=False,
                                v1_multiscale=False, disable_motion_masking=False,
                                no_matching_augmentation=False, batch_size=batch)
    tr = types.SimpleNamespace(opt=opt, models=models, device=torch.device("cpu"), num_scales=4,
                               num_pose_frames=2, matching_ids=[0, -1], train_teacher_and_pose=True,
                               min_depth_tracker=TRACKERS[0], max_depth_tracker=TRACKERS[1],
                               ssim=SSIM(), backproject_depth={}, project_3d={})
    for name in ["process_batch", "predict_poses", "generate_images_pred", "compute_losses",
                 "compute_reprojection_loss", "compute_matching_mask", "update_adaptive_depth_bins"]:
        setattr(tr, name, types.MethodType(getattr(published_trainer.Trainer, name), tr))
    tr.compute_loss_masks = published_trainer.Trainer.compute_loss_masks
    for s in range(4):
        tr.backproject_depth[s] = BackprojectDepth(batch, height // 2 ** s, width // 2 ** s)
        tr.project_3d[s] = Project3D(batch, height // 2 ** s, width // 2 ** s)
    return tr


def train_inputs(assets, width, height):
    inputs = {}
    items = triplets(assets, width, height)
    for fid, j in [(-1, 0), (0, 1), (1, 2)]:
        levels = []
        for item in items:
            pyramid = [item[j].resize((width, height), Image.LANCZOS)]
            for s in range(1, 4):
                pyramid.append(pyramid[-1].resize((width // 2 ** s, height // 2 ** s), Image.LANCZOS))
            levels.append([transforms.ToTensor()(p) for p in pyramid])
        for s in range(4):
            stacked = torch.stack([lv[s] for lv in levels])
            inputs[("color", fid, s)] = stacked
            inputs[("color_aug", fid, s)] = stacked.clone()
    for s in range(4):
        k = scaled_k(KITTI_K, width // 2 ** s, height // 2 ** s)
        inputs[("K", s)] = torch.from_numpy(k).float()[None].repeat(len(items), 1, 1)
        inputs[("inv_K", s)] = torch.from_numpy(np.linalg.pinv(k)).float()[None].repeat(len(items), 1, 1)
    return inputs


def one_step(weights, inputs, draws, width, height):
    """The published trainer's forward and backward pass on fresh copies of the weights, the
    matching augmentation decided by `draws` (one random() value per item)."""
    models = build(height, width)
    for name, m in models.items():
        state = torch.load(os.path.join(weights, name + ".pth"))
        if name == "encoder":
            for key in ["height", "width", "min_depth_bin", "max_depth_bin"]:
                state.pop(key)
            # The geometry buffers are the 640x192 encoder's: this one's are its own.
            state = {k: v for k, v in state.items() if not k.startswith(("backprojector", "projector"))}
            m.load_state_dict(state, strict=False)
        else:
            m.load_state_dict(state)
        m.train()
    outputs_of = watch_bias_outputs(models)
    tr = trainer_for(models, width, height, 2)
    values = iter(draws)
    published_trainer.random.random = lambda: next(values)
    batch = {k: v.clone() for k, v in inputs.items()}
    outputs, losses = tr.process_batch(batch, is_train=True)
    # The no-gradient pose the cost volume matched with (before any augmentation zeroed it).
    outputs[("relative_pose", -1)] = batch[("relative_pose", -1)]
    for m in models.values():
        m.zero_grad()
    losses["loss"].backward()
    norms = {}
    for name, m in models.items():
        for pname, p in m.named_parameters():
            if p.grad is not None:
                norms[f"{name}.{pname}"] = float(p.grad.norm())
    scalars = {k: float(v) for k, v in losses.items()}
    return models, tr, outputs, scalars, (norms, bias_magnitudes(outputs_of))


def watch_bias_outputs(models):
    """Keeps, for every convolution and BatchNorm with a bias, its outputs that carry gradients
    (gradient retained; a network called more than once has one per call)."""
    kept = {}
    for name, m in models.items():
        for path, module in m.named_modules():
            if isinstance(module, (torch.nn.Conv2d, torch.nn.BatchNorm2d)) and module.bias is not None:
                def hook(_module, _inputs, out, key=f"{name}.{path}.bias"):
                    if out.requires_grad:
                        out.retain_grad()
                        kept.setdefault(key, []).append(out)
                module.register_forward_hook(hook)
    return kept


def bias_magnitudes(outputs_of):
    """A bias's gradient is the sum of its outputs' gradients over the calls, the batch and the
    pixels; where that sum cancels, each implementation's rounding of the summands dominates its
    relative error. The norm over channels of the summed magnitudes is the scale to compare that
    error with."""
    magnitudes = {}
    for key, outs in outputs_of.items():
        sums = [o.grad.abs().sum((0, 2, 3)) for o in outs if o.grad is not None]
        if sums:
            magnitudes[key] = float(torch.stack(sums).sum(0).norm())
    return magnitudes


def make_train(weights, out, assets, manifest):
    folder = os.path.join(out, "train")
    width, height = 320, 96
    inputs = train_inputs(assets, width, height)
    for (kind, fid, s), v in ((k, v) for k, v in inputs.items() if k[0] == "color"):
        save_npy(folder, f"color_{fid}_{s}", v)
    for s in range(4):
        save_npy(folder, f"K_{s}", inputs[("K", s)])
    # No augmentation: every draw at or above 0.5.
    models, tr, outputs, losses, (norms, magnitudes) = one_step(weights, inputs, [0.9, 0.9], width, height)
    save_npy(folder, "cam_T_cam_-1", outputs[("cam_T_cam", 0, -1)])
    save_npy(folder, "cam_T_cam_1", outputs[("cam_T_cam", 0, 1)])
    save_npy(folder, "relative_pose_-1", outputs[("relative_pose", -1)])
    save_npy(folder, "lowest_cost", outputs["lowest_cost"])
    save_npy(folder, "consistency_mask", outputs["consistency_mask"])
    for s in range(4):
        save_npy(folder, f"disp{s}", outputs[("disp", s)])
        save_npy(folder, f"mono_disp{s}", outputs[("mono_disp", s)])
    bn = models["mono_encoder"].encoder.bn1
    manifest["train"] = {
        "batch": 2, "height": height, "width": width, "losses": losses, "grad_norms": norms,
        "bias_grad_magnitudes": magnitudes,
        "min_depth_tracker_before": TRACKERS[0], "max_depth_tracker_before": TRACKERS[1],
        "min_depth_tracker_after": tr.min_depth_tracker, "max_depth_tracker_after": tr.max_depth_tracker,
        "mono_encoder.encoder.bn1.running_mean[:4]": bn.running_mean[:4].tolist(),
        "mono_encoder.encoder.bn1.running_var[:4]": bn.running_var[:4].tolist(),
    }
    # Item 0 a static camera (draw < 0.25), item 1 without a cost volume (0.25 <= draw < 0.5).
    _, _, outputs, losses, (norms, magnitudes) = one_step(weights, inputs, [0.1, 0.3], width, height)
    save_npy(folder, "augmented_disp0", outputs[("disp", 0)])
    save_npy(folder, "augmented_lowest_cost", outputs["lowest_cost"])
    save_npy(folder, "augmented_consistency_mask", outputs["consistency_mask"])
    manifest["train_augmented"] = {"augmentation": ["static_camera", "zero_cost_volume"],
                                   "losses": losses, "grad_norms": norms, "bias_grad_magnitudes": magnitudes}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--assets", default=os.path.join(HERE, "..", "assets"))
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    random.seed(args.seed)
    rng = np.random.default_rng(args.seed)
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    models = build(192, 640)
    for m in models.values():
        randomise(m, rng)
    weights = os.path.join(args.out, "weights")
    save_weights(models, weights, 192, 640)
    manifest = {"weights": {"height": 192, "width": 640, "min_depth_bin": BINS[0], "max_depth_bin": BINS[1]},
                "seed": args.seed}
    make_infer(models, args.out, args.assets)
    make_train(weights, args.out, args.assets, manifest)
    with open(os.path.join(args.out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=1)
    print(f"reference written to {args.out} (seed {args.seed})")


if __name__ == "__main__":
    main()
