"""How clearly the photometric losses, given ground-truth poses, prefer ground-truth depth over wrong depth.

For the held-out synthetic sequences (``geometry.synthetic.HELD_OUT_SEEDS``, both families) and each frame
step k, every target t is compared with its sources t-k and t+k under ground-truth poses, and the loss of GT
depth is set against: constant depth (the frame's median), a blurred GT (15x15 box), half and one-and-a-half
contrast (median * (gt/median)^0.5 and ^1.5) and a wrong scale (x0.7, x1.4); and, with GT depth, wrong poses:
no translation, identity, half and double translation. Losses: the patch loss with the fixed 3x3 stride-2
pattern on DSO keypoints, min over sources, in both readings ("centre": the paper's, as trained; "support":
P2Net's), the per-pixel SSIM+L1 loss with Monodepth2's auto-mask, and the single-frame illumination-decline
loss (``learning.losses.illumination_decline_loss``: the shading under the camera's own light). The margin
``loss(variant) - loss(gt)`` is the depth signal a network can learn from; this is the measurement behind
the cpu preset's ``data.frame_step_max``. ``--appearance`` renders the sequences with rendering effects
changed (which effect misleads a loss), ``--specular-threshold`` adds each loss with specular highlights
left out (``_masked``), ``--light-falloff`` with the near-light gain (``_lightE``), ``--gamma-min`` the
illumination loss with a free gamma (``_gammaG``), ``--without-cos`` without its cos term (``_nocos``);
results per family and per sequence.

    python -m experiments.loss_landscape [--steps 1 3] [--size 128 96] [--frames 20] [--only I ...]
        [--appearance FIELD=VALUE ...] [--specular-threshold T] [--light-falloff E ...] [--gamma G]
        [--gamma-min G ...] [--without-cos]
        [--out experiments/results/loss_landscape.json]
"""

from __future__ import annotations

import argparse
import itertools

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from experiments.common import (
    add_appearance_argument,
    add_output_argument,
    appearance_overrides,
    frames_tensor,
    held_out_sequences,
)
from geometry.keypoints import select_keypoints
from geometry.photometric import specular_mask
from geometry.warp import warp_sources
from hybrid.io import write_json
from learning.losses import illumination_decline_loss, min_reprojection_loss
from learning.patchmatch import patch_photometric_loss, support_pixels


def variants(gt: torch.Tensor) -> dict[str, torch.Tensor]:
    med = gt.median()
    return {
        "gt": gt,
        "constant": torch.full_like(gt, float(med)),
        "blur15": F.avg_pool2d(F.pad(gt, (7, 7, 7, 7), mode="replicate"), 15, 1),
        "contrast0.5": med * (gt / med) ** 0.5,
        "contrast1.5": med * (gt / med) ** 1.5,
        "scale0.7": gt * 0.7,
        "scale1.4": gt * 1.4,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, nargs="+", default=[1, 3])
    p.add_argument("--size", type=int, nargs=2, default=[128, 96], metavar=("W", "H"))
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--sequences", type=int, default=4)
    p.add_argument("--keypoints", type=int, default=384)
    p.add_argument("--gamma", type=float, default=2.2, help="display gamma of the illumination-decline loss")
    p.add_argument(
        "--only", type=int, nargs="+", help="these held-out sequence indices instead of --sequences"
    )
    p.add_argument(
        "--specular-threshold",
        type=float,
        default=0.0,
        help="> 0 adds each loss with specular highlights left out (geometry.photometric.specular_mask at this "
        "threshold: keypoints outside the target's, pixels and samples outside every frame's; names get _masked)",
    )
    p.add_argument(
        "--light-falloff",
        type=float,
        nargs="+",
        default=[0.0],
        help="near-light gain exponents of the warped sources (0: brightness constancy; loss names get _lightE)",
    )
    p.add_argument(
        "--gamma-min",
        type=float,
        nargs="+",
        default=[],
        help="adds the illumination loss with its gamma free in [G, --gamma] (names get _gammaG)",
    )
    p.add_argument(
        "--without-cos",
        action="store_true",
        help="adds every illumination loss without its cos term (the normals from the depth; names get _nocos)",
    )
    add_output_argument(p, "loss_landscape")
    add_appearance_argument(p)
    args = p.parse_args(argv)
    overrides = appearance_overrides(p, args.appearance)
    torch.set_num_threads(args.threads)
    acc: dict = {}
    sequences = held_out_sequences(tuple(args.size), args.frames, args.sequences, args.only, **overrides)
    for seq in tqdm(sequences, desc="sequences"):
        scene = seq.scene
        images = frames_tensor(seq.images)
        depths = torch.from_numpy(seq.depths)[:, None].float().clamp(min=1.0)
        world_from_cam = torch.from_numpy(seq.world_from_camera).double()
        K = torch.from_numpy(seq.K).float()[None]
        k_max = max(args.steps)
        if args.specular_threshold > 0:
            usable_frames = ~specular_mask(images, args.specular_threshold)  # every frame's, N,1,H,W
        for t in range(k_max, len(images) - k_max):  # the same targets for every step
            target = images[t : t + 1]
            masking = [None]
            if args.specular_threshold > 0:
                masking.append(usable_frames)
            keypoints = {}
            for usable in masking:
                kp, kv = select_keypoints(
                    target, args.keypoints, seed=0, mask=None if usable is None else usable[t : t + 1]
                )
                keypoints[usable is None] = (kp, kv, support_pixels(kp, None, 2))
            for k in args.steps:
                idx = (t - k, t + k)
                sources = images[list(idx)][None]
                src_from_tgt = torch.stack(
                    [(torch.linalg.inv(world_from_cam[j]) @ world_from_cam[t]).float() for j in idx]
                )[None]
                gt_depth = depths[t : t + 1]
                cases = [(name, d, src_from_tgt) for name, d in variants(gt_depth).items()]
                for name, scale in (("pose:no_translation", 0.0), ("pose:t_x0.5", 0.5), ("pose:t_x2", 2.0)):
                    pose = src_from_tgt.clone()
                    pose[..., :3, 3] *= scale
                    cases.append((name, gt_depth, pose))
                cases.append(("pose:identity", gt_depth, torch.eye(4).expand_as(src_from_tgt)))
                for (name, depth, pose), e, usable in itertools.product(cases, args.light_falloff, masking):
                    kp, kv, support = keypoints[usable is None]
                    masks = {}
                    if usable is not None:
                        masks = dict(target_mask=usable[t : t + 1], source_masks=usable[list(idx)][None])
                    warped, valid = warp_sources(sources, depth, pose, K, e, masks.get("source_masks"))
                    pixel = min_reprojection_loss(
                        target,
                        warped,
                        valid,
                        None if usable is None else usable[t : t + 1],
                        identity=sources,
                    )
                    patch = {
                        mode: patch_photometric_loss(
                            target,
                            sources,
                            depth,
                            pose,
                            K,
                            kp,
                            kv,
                            support,
                            projection=mode,
                            light_falloff=e,
                            **masks,
                        )[0]
                        for mode in ("support", "centre")
                    }
                    suffix = (f"_light{e:g}" if e > 0 else "") + ("" if usable is None else "_masked")
                    # single-frame: the shading under the camera's light (sees no pose, so pose rows equal gt)
                    lit = None if usable is None else usable[t : t + 1]
                    illumination = {
                        "illumination"
                        + (f"_gamma{g:g}" if g else "")
                        + ("" if normals else "_nocos"): illumination_decline_loss(
                            target, depth, K, args.gamma, lit, gamma_min=g, use_normals=normals
                        )
                        for g in [None, *args.gamma_min]
                        for normals in ([True, False] if args.without_cos else [True])
                    }
                    for loss_name, value in (
                        ("patch_support", patch["support"]),
                        ("patch_centre", patch["centre"]),
                        ("pixel_automask", pixel),
                        *illumination.items(),
                    ):
                        acc.setdefault((scene, seq.seed, k, loss_name + suffix, name), []).append(
                            float(value)
                        )
    results: dict = {}
    per_sequence: dict = {}
    for (scene, seed, k, loss_name, name), values in acc.items():
        per_sequence.setdefault(f"{scene}-{seed}", {}).setdefault(f"step{k}", {}).setdefault(loss_name, {})[
            name
        ] = float(np.mean(values))
        family = results.setdefault(scene, {}).setdefault(f"step{k}", {}).setdefault(loss_name, {})
        family.setdefault(name, []).extend(values)
    for by_step in results.values():
        for by_loss in by_step.values():
            for by_variant in by_loss.values():
                for name, values in by_variant.items():
                    by_variant[name] = float(np.mean(values))
    for scene, by_step in results.items():
        for step, by_loss in by_step.items():
            for loss_name, by_variant in by_loss.items():
                gt = by_variant["gt"]
                margins = "  ".join(f"{n} {v - gt:+.5f}" for n, v in by_variant.items() if n != "gt")
                print(f"{scene:8s} {step:6s} {loss_name:15s} gt {gt:.5f}  margins: {margins}")
    report = {
        "size": args.size,
        "frames": args.frames,
        "appearance": overrides,
        "results": results,
        "per_sequence": per_sequence,
    }
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
