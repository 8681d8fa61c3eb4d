"""Is a trained student held back by its depth or by its poses? A diagnostic on training-like batches.

Takes 8 samples (frame step ``--step``, no augmentation) from the checkpoint's synthetic training data and
prints the training's patch loss (auto-masked keypoints, as in the training) for the student's depth, its
contrast stretched (median * (d / median)^k) and ground-truth depth at the student's scale, each with the
student's own poses and with ground-truth poses scaled to the student's depth. If the loss barely moves with
the depth under the student's poses but does under ground-truth poses, the poses are the bottleneck.

    python -m experiments.probe_student runs/cpu/checkpoints/student.pt [--step 3]
        [--out experiments/results/probe_student.json]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch.utils.data import default_collate

from experiments.common import add_output_argument
from hybrid.data.samples import TripletDataset
from hybrid.data.sources import load_sequences
from hybrid.io import write_json
from hybrid.models import load_student
from learning.patchmatch import patch_photometric_loss


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--step", type=int, default=3, help="frame step of the probed samples")
    p.add_argument("--samples", type=int, nargs="+", default=[6, 12, 18, 24, 36, 70, 80, 90])
    add_output_argument(p, "probe_student")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    loaded = load_student(args.checkpoint)
    model, cfg = loaded.model, loaded.cfg
    cfg.data.synth_sequences = 2
    ds = TripletDataset(
        load_sequences(["synthetic"], cfg),
        cfg.data.width,
        cfg.data.height,
        static_prob=0.0,
        zero_cv_prob=0.0,
        color_aug=False,
        num_keypoints=cfg.model.num_keypoints,
        frame_step_max=args.step,
        frame_step_fixed=True,
    )
    idx = [i for i in args.samples if i < len(ds)]
    batch = default_collate([ds[i] for i in idx])
    with torch.no_grad():
        poses = model.predict_poses(batch["images"], batch["offsets"])
        sources, src_from_tgt, valid, zero_cv = model.cost_volume_inputs(batch, batch["images"], poses)
        out = model.depth_net(batch["images"][:, 0], sources, src_from_tgt, batch["K"], valid, zero_cv)
        support = model.patchmatch(out["penultimate"], batch["keypoints_xy"])
        images = batch["images"]
        loss_sources = images[:, batch["loss_sources"][0]]
        student_pose = model.loss_source_poses(batch, poses)
        depth = out["depth"]
        gt = batch["depth_gt"].clamp(min=1.0)
        med = depth.flatten(1).median(1).values.view(-1, 1, 1, 1)
        gt_med = gt.flatten(1).median(1).values.view(-1, 1, 1, 1)
        gt_pose = []
        for b, i in enumerate(idx):
            s, t = ds.index[i]
            T = ds.sequences[s].world_from_camera
            k = ds.frame_step(i, t, len(ds.sequences[s]))
            rows = []
            for o in (-1, 1):
                g = torch.from_numpy(np.linalg.inv(T[t + o * k]) @ T[t]).float()
                g[:3, 3] *= float(med[b] / gt_med[b])
                rows.append(g)
            gt_pose.append(torch.stack(rows))
        gt_pose = torch.stack(gt_pose)
        depths = {f"student^{k}": med * (depth / med) ** k for k in (1, 2, 3)}
        depths["ground truth"] = gt / gt_med * med
        eye = torch.eye(4).expand_as(student_pose)
        kp = (batch["keypoints_xy"], batch["keypoints_valid"], support)
        rows = []
        print(f"{'poses':14s} {'depth':14s} {'kept':>5s} {'patch loss':>10s}")
        for pose_name, pose in (("student", student_pose), ("ground truth", gt_pose)):
            for depth_name, d in depths.items():
                _, per = patch_photometric_loss(images[:, 0], loss_sources, d, pose, batch["K"], *kp)
                _, ident = patch_photometric_loss(images[:, 0], loss_sources, d, eye, batch["K"], *kp)
                keep = (per > 0) & batch["keypoints_valid"] & (per < ident)
                loss = float((per * keep).sum() / keep.sum().clamp(min=1))
                kept = float(keep.float().mean())
                rows.append({"poses": pose_name, "depth": depth_name, "kept": kept, "patch_loss": loss})
                print(f"{pose_name:14s} {depth_name:14s} {kept:5.2f} {loss:10.4f}")
    report = {"checkpoint": str(args.checkpoint), "step": args.step, "samples": idx, "rows": rows}
    write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
