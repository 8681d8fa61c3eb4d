"""How much depth does a plane-sweep cost volume hold before any learning? For held-out rendered frames and
ground-truth poses, the lowest-cost plane of a cost volume built from light-insensitive features is scored
as a depth map (Abs Rel after per-frame median scaling, against constant depth), for each input size, lookup
step (the lookup frame is t - step) and matching stride (the feature map is 1/stride of the input), with the
planes spanning the frame's true depth range. It also reports how far the sweep moves a pixel across the
planes (median over pixels, in feature pixels): a cost volume whose planes all land within a pixel cannot
tell them apart.

Two kinds of features, the two choices of ``model.matching``: ``gradients``, the contrast-normalised
gradients of the log intensity (``geometry.photometric.gradient_features``), which the co-located light's
fall-off (it changes every pixel's brightness between frames) does not move; and ``resnet``, the student's
own learned features at initialisation (no ImageNet weights can be had here). Costs are aggregated over
``--window`` x ``--window`` feature pixels.

    python -m experiments.cost_volume_information [--sizes 128x96 320x256] [--steps 1 3] [--strides 4 2]
        [--planes 32] [--frames 12] [--out experiments/results/cost_volume_information.json]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.camera import sweep_span
from geometry.photometric import gradient_features
from geometry.synthetic import held_out_scene
from hybrid.cli import size_argument
from hybrid.evaluation.depth import evaluate_depth
from hybrid.io import write_json
from learning.cost_volume import build_cost_volume, depth_bins, lowest_cost_depth
from learning.depth_net import feature_intrinsics


def resnet_features(images: torch.Tensor, stride: int) -> torch.Tensor:
    """The student's own matching features at initialisation (ResNet-18 conv1..layer1, seed 0): 1/4 of the
    input; ``stride`` 2 takes the 1/2 map before the max-pool."""
    from learning.depth_net import FeatureExtractor

    torch.manual_seed(0)
    with torch.no_grad():
        half, quarter = FeatureExtractor().eval()(images)
    return {2: half, 4: quarter}[stride]


FEATURES = {"gradients": gradient_features, "resnet": resnet_features}  # the two choices of model.matching


def score(
    size, step: int, stride: int, planes: int, frames: int, window: int, sequences, features: str
) -> dict:
    W, H = size
    per_scene: dict[str, dict[str, list]] = {}
    spans = []
    for i, seq in enumerate(sequences):
        scene = held_out_scene(i)
        images = frames_tensor(seq.images)
        feats = FEATURES[features](images, stride)
        h, w = feats.shape[-2:]
        K = torch.from_numpy(seq.K).float()
        K_feat = feature_intrinsics(K[None], stride)[0]  # both put feature pixel j at input pixel s * j
        acc = per_scene.setdefault(scene, {"gt": [], "cv": [], "constant": []})
        for t in range(step, len(images)):
            T = torch.from_numpy(np.linalg.inv(seq.world_from_camera[t - step]) @ seq.world_from_camera[t])
            gt = seq.depths[t]
            valid = gt[(gt > 1e-3) & (gt < 150)]
            lo, hi = float(np.percentile(valid, 1)), float(np.percentile(valid, 99))
            bins = depth_bins(lo, hi, planes)
            cost = build_cost_volume(
                feats[t : t + 1], feats[t - step][None, None], T.float()[None, None], K_feat[None], bins
            )
            if window > 1:
                cost = F.avg_pool2d(cost, window, 1, window // 2, count_include_pad=False)
            depth = lowest_cost_depth(cost, bins)
            full = F.interpolate(depth, size=(H, W), mode="nearest")[0, 0].numpy()
            acc["gt"].append(gt)
            acc["cv"].append(full)
            acc["constant"].append(np.ones_like(gt))
            spans.append(float(sweep_span(K_feat, T[None], lo, hi, (h, w))[0]))
    out = {"features": features, "size": list(size), "step": step, "stride": stride, "feature_size": [w, h]}
    out["planes"] = planes
    out["sweep_span_px_median"] = float(np.median(spans))
    for scene, acc in per_scene.items():
        for name in ("cv", "constant"):
            out[f"{scene}_{name}"] = evaluate_depth(acc["gt"], acc[name], max_depth=150.0)["abs_rel"]["mean"]
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=size_argument(lo=32, hi=4096), nargs="+", default=[(128, 96), (320, 256)])
    p.add_argument("--steps", type=int, nargs="+", default=[1, 3])
    p.add_argument("--strides", type=int, nargs="+", default=[4, 2])
    p.add_argument("--planes", type=int, default=32)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--window", type=int, default=7, help="cost aggregation window in feature pixels")
    p.add_argument("--features", nargs="+", choices=list(FEATURES), default=list(FEATURES))
    add_output_argument(p, "cost_volume_information")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    for size in args.sizes:
        sequences = held_out_sequences(tuple(size), args.frames, args.sequences)
        for features in args.features:
            for stride in args.strides:
                for step in args.steps:
                    row = score(
                        size, step, stride, args.planes, args.frames, args.window, sequences, features
                    )
                    rows.append(row)
                    print(
                        f"{features:9s} {size[0]}x{size[1]} stride {stride} step {step}: "
                        f"sweep {row['sweep_span_px_median']:.2f} px; "
                        + "  ".join(
                            f"{s} {row[f'{s}_cv']:.3f} (const {row[f'{s}_constant']:.3f})"
                            for s in ("lumen", "surface")
                            if f"{s}_cv" in row
                        ),
                        flush=True,
                    )
    report = {"planes": args.planes, "frames": args.frames, "window": args.window, "rows": rows}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
