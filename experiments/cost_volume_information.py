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

``--poses-from CKPT`` repeats the sweep at the checkpoint's size with the poses a trained student would
use: its PoseNet's consecutive estimates, chained as in streaming inference. Two rows per setting:
``posenet`` (its poses and its learned plane range: what its cost volume sees) and ``posenet_direction``
(its rotation and translation direction with the true translation length and the true depth range: what
the direction alone costs), ``two_view`` (the classical two-view rotation and direction of
``geometry.two_view.relative_pose``, DIS flow and an essential matrix, with the true length and range) and
``posenet_refined`` (its pose refined by direct alignment: the gradient features of the lookup frame warped
onto the target through the student's own single-frame depth, L1, 80 Adam steps on a 6-DoF update; its
learned range) and ``pnp`` (PnP on DIS flow against the student's own single-frame depth of the target,
``geometry.two_view.depth_relative_pose``; the translation is in that depth's unit, so the planes span its
range). ``pnp_true_depth`` does the same against the true depth (PnP's bound). Each estimated row also gives
the median translation-direction error in degrees (and the PnP rows how often PnP succeeded).

    python -m experiments.cost_volume_information [--sizes 128x96 320x256] [--steps 1 3] [--strides 4 2]
        [--planes 32] [--frames 12] [--poses-from STUDENT_CKPT] [--pose-modes ...] [--pnp-size WxH]
        [--out experiments/results/cost_volume_information.json]
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from experiments.common import add_output_argument, frames_tensor, held_out_sequences
from geometry.camera import pose_from_axis_angle, sweep_span
from geometry.photometric import gradient_features
from geometry.synthetic import held_out_scene
from geometry.two_view import depth_relative_pose, relative_pose
from geometry.warp import warp_image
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


def chained_poses(pose_net, images: torch.Tensor) -> np.ndarray:
    """world_from_camera ``N,4,4`` of frames ``N,3,H,W`` from a PoseNet's consecutive estimates (frame 0 is
    the world), as ``learning.inference.StreamingDepth`` chains them."""
    world = [np.eye(4)]
    with torch.no_grad():
        for t in range(1, len(images)):
            cur_from_prev = pose_net(images[t - 1 : t], images[t : t + 1])[0].double().numpy()
            world.append(world[-1] @ np.linalg.inv(cur_from_prev))
    return np.stack(world)


def refine_pose(
    target: torch.Tensor,
    source: torch.Tensor,
    depth: torch.Tensor,
    src_from_tgt: torch.Tensor,
    K: torch.Tensor,
    iterations: int = 80,
) -> torch.Tensor:
    """Direct alignment: ``src_from_tgt`` ``1,4,4`` updated to minimise the L1 gap between the target's
    gradient features and the source's warped onto it through ``depth`` ``1,1,H,W`` (light-insensitive, as
    the cost volume's); rotation step 2e-3 rad, translation step 2% of the initial length."""
    g_tgt, g_src = gradient_features(target, 1), gradient_features(source, 1)
    w = torch.zeros(1, 3, requires_grad=True)
    v = torch.zeros(1, 3, requires_grad=True)
    length = float(src_from_tgt[0, :3, 3].norm()) + 1e-3
    optim = torch.optim.Adam([{"params": [w], "lr": 2e-3}, {"params": [v], "lr": 0.02 * length}])
    for _ in range(iterations):
        warped, valid = warp_image(g_src, depth, pose_from_axis_angle(w, v) @ src_from_tgt, K)
        loss = ((warped - g_tgt).abs().sum(1, keepdim=True) * valid).sum() / valid.sum().clamp(min=1)
        optim.zero_grad()
        loss.backward()
        optim.step()
    return (pose_from_axis_angle(w, v) @ src_from_tgt).detach()


def _direction_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def score(
    size,
    step: int,
    stride: int,
    planes: int,
    frames: int,
    window: int,
    sequences,
    features: str,
    student=None,
    poses: str = "truth",
    pnp_sequences=None,
    spacing: str = "linear",
    fixed_range: tuple[float, float] | None = None,
) -> dict:
    """One row. ``poses``: "truth"; with a ``student``, "posenet" (its poses, its learned range) or
    "posenet_direction" (its rotation and direction, the true length and range)."""
    W, H = size
    per_scene: dict[str, dict[str, list]] = {}
    spans, direction_errors, pnp_ok = [], [], []
    for i, seq in enumerate(sequences):
        scene = held_out_scene(i)
        images = frames_tensor(seq.images)
        posenet = poses in ("posenet", "posenet_direction", "posenet_refined")
        estimated = chained_poses(student.pose_net, images) if posenet else None
        feats = FEATURES[features](images, stride)
        h, w = feats.shape[-2:]
        K = torch.from_numpy(seq.K).float()
        K_feat = feature_intrinsics(K[None], stride)[0]  # both put feature pixel j at input pixel s * j
        acc = per_scene.setdefault(scene, {"gt": [], "cv": [], "constant": []})
        for t in range(step, len(images)):
            T_true = np.linalg.inv(seq.world_from_camera[t - step]) @ seq.world_from_camera[t]
            gt = seq.depths[t]
            valid = gt[(gt > 1e-3) & (gt < 150)]
            lo, hi = float(np.percentile(valid, 1)), float(np.percentile(valid, 99))
            if poses in ("pnp", "pnp_true_depth"):
                # PnP on DIS flow against a depth map of frame t: the student's own single-frame depth (what
                # streaming inference has before its multi-frame pass) or the truth; translation in the
                # depth's unit, so the planes span that depth map's range
                if poses == "pnp":
                    with torch.no_grad():
                        d_t = student(images[t : t + 1], None, None, K[None])["depth"][0, 0].numpy()
                else:
                    d_t = gt.astype(np.float64)
                # the flow on the same frames at a higher resolution (as a video gives them), the depth
                # map upsampled to them
                pseq = seq if pnp_sequences is None else pnp_sequences[i]
                d_flow = (
                    d_t
                    if pseq is seq
                    else cv2.resize(d_t, pseq.images.shape[2:0:-1], interpolation=cv2.INTER_LINEAR)
                )
                if poses == "pnp_true_depth" and pseq is not seq:
                    d_flow = pseq.depths[t].astype(np.float64)
                est = depth_relative_pose(pseq.images[t], pseq.images[t - step], d_flow, pseq.K, pseq.mask)
                if poses == "pnp":
                    d_valid = d_t[d_t > 0]
                    lo, hi = float(np.percentile(d_valid, 1)), float(np.percentile(d_valid, 99))
                    if fixed_range is not None:  # the fixed range, brought to the student's scale
                        s = float(np.median(d_valid)) / float(np.sqrt(fixed_range[0] * fixed_range[1]))
                        lo, hi = fixed_range[0] * s, fixed_range[1] * s
                T_est = est.b_from_a if est.ok else np.eye(4)
                direction_errors.append(_direction_error_deg(T_est[:3, 3], T_true[:3, 3]))
                pnp_ok.append(bool(est.ok))
                T_true = T_est
            elif poses == "two_view":
                est = relative_pose(seq.images[t], seq.images[t - step], seq.K)  # source_from_target
                T_est = est.b_from_a.copy()
                T_est[:3, 3] *= np.linalg.norm(T_true[:3, 3])
                direction_errors.append(_direction_error_deg(T_est[:3, 3], T_true[:3, 3]))
                T_true = T_est
            elif estimated is not None:
                T_est = np.linalg.inv(estimated[t - step]) @ estimated[t]
                if poses in ("posenet", "posenet_refined"):
                    r = student.depth_net.cost_volume.depth_range
                    lo, hi = float(r.d_min), float(r.d_max)
                    if poses == "posenet_refined":
                        with torch.no_grad():
                            depth = student(images[t : t + 1], None, None, K[None])["depth"]
                        T_est = (
                            refine_pose(
                                images[t : t + 1],
                                images[t - step : t - step + 1],
                                depth,
                                torch.from_numpy(T_est).float()[None],
                                K[None],
                            )[0]
                            .double()
                            .numpy()
                        )
                else:
                    length = np.linalg.norm(T_true[:3, 3]) / max(np.linalg.norm(T_est[:3, 3]), 1e-9)
                    T_est[:3, 3] *= length
                direction_errors.append(_direction_error_deg(T_est[:3, 3], T_true[:3, 3]))
                T_true = T_est
            T = torch.from_numpy(T_true)
            if fixed_range is not None and poses in (
                "truth",
                "two_view",
                "posenet_direction",
                "pnp_true_depth",
            ):
                lo, hi = fixed_range  # planes fixed over the scenes' range, not fitted to this frame's truth
            bins = depth_bins(lo, hi, planes, spacing)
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
    out["poses"] = poses
    out["planes"] = planes
    out["spacing"] = spacing
    out["fixed_range"] = list(fixed_range) if fixed_range is not None else None
    if pnp_sequences is not None and poses.startswith("pnp"):
        out["pnp_flow_size"] = [int(pnp_sequences[0].images.shape[2]), int(pnp_sequences[0].images.shape[1])]
    out["sweep_span_px_median"] = float(np.median(spans))
    if direction_errors:
        out["direction_error_deg_median"] = float(np.median(direction_errors))
    if pnp_ok:
        out["pnp_ok_fraction"] = float(np.mean(pnp_ok))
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
    p.add_argument("--poses-from", metavar="CKPT", help="a student checkpoint: also its PoseNet's poses")
    p.add_argument("--spacing", choices=["linear", "inverse"], default="linear", help="the planes' spacing")
    p.add_argument(
        "--fixed-range",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        help="planes over this depth range (mm) for the rows in true units, instead of each frame's true "
        "1-99th percentiles (an oracle's range)",
    )
    p.add_argument(
        "--pnp-size",
        type=size_argument(lo=32, hi=4096),
        metavar="WxH",
        help="the pnp rows take their flow on the same frames rendered at this size (default: the sweep's)",
    )
    p.add_argument(
        "--pose-modes",
        nargs="+",
        choices=[
            "truth",
            "posenet",
            "posenet_direction",
            "posenet_refined",
            "two_view",
            "pnp",
            "pnp_true_depth",
        ],
        help="which poses (default: truth; with --poses-from all but pnp_true_depth)",
    )
    add_output_argument(p, "cost_volume_information")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    student, pose_modes, sizes = None, ["truth"], args.sizes
    if args.poses_from:
        from hybrid.models import load_student

        loaded = load_student(args.poses_from)
        student = loaded.model
        pose_modes = ["truth", "posenet", "posenet_direction", "posenet_refined", "two_view", "pnp"]
        sizes = [(loaded.cfg.data.width, loaded.cfg.data.height)]
    if args.pose_modes:
        pose_modes = args.pose_modes
    needs_student = {"posenet", "posenet_direction", "posenet_refined", "pnp"} & set(pose_modes)
    if needs_student and student is None:
        p.error(f"--pose-modes {' '.join(sorted(needs_student))} need(s) --poses-from STUDENT_CKPT")
    rows = []
    for size in sizes:
        sequences = held_out_sequences(tuple(size), args.frames, args.sequences)
        pnp_sequences = (
            held_out_sequences(tuple(args.pnp_size), args.frames, args.sequences)
            if args.pnp_size and any(m.startswith("pnp") for m in pose_modes)
            else None
        )
        for features in args.features:
            for stride in args.strides:
                for step in args.steps:
                    for poses in pose_modes:
                        row = score(
                            size,
                            step,
                            stride,
                            args.planes,
                            args.frames,
                            args.window,
                            sequences,
                            features,
                            student,
                            poses,
                            pnp_sequences,
                            args.spacing,
                            tuple(args.fixed_range) if args.fixed_range else None,
                        )
                        rows.append(row)
                        print(
                            f"{features:9s} {size[0]}x{size[1]} stride {stride} step {step} {poses:17s}: "
                            f"sweep {row['sweep_span_px_median']:.2f} px; "
                            + "  ".join(
                                f"{s} {row[f'{s}_cv']:.3f} (const {row[f'{s}_constant']:.3f})"
                                for s in ("lumen", "surface")
                                if f"{s}_cv" in row
                            ),
                            flush=True,
                        )
    report = {"planes": args.planes, "frames": args.frames, "window": args.window, "rows": rows}
    if args.poses_from:
        report["poses_from"] = str(args.poses_from)
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
