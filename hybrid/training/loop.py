"""The training loop shared by the teacher's and the student's stages: deterministic batches, Adam with a
step schedule, checkpoints, ``log.jsonl`` and TensorBoard logs, exact resume, a stop with a message on a
non-finite loss, and DistributedDataParallel under ``torchrun``.

Checkpoints of a stage ``name`` (``student`` or ``teacher``), all written atomically into ``checkpoints/``:
``name.pt`` the latest weights with the config (what ``hybrid.reconstruct`` and ``hybrid.evaluate`` read),
``name-stepNNNNNNN.pt`` the weights of the newest ``keep_last`` checkpoints, and ``name_state.pt`` the latest
full state (weights, optimiser, schedule, RNG) that ``--resume`` continues from.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn

from hybrid.checkpoint import prune_checkpoints, save_checkpoint
from hybrid.config import TrainConfig, config_to_dict
from hybrid.data.samples import TripletDataset
from hybrid.errors import TrainingError
from hybrid.io import append_json_line

__all__ = ["Dist", "Loop", "init_distributed", "lr_factor", "total_steps", "weights_digest"]

logger = logging.getLogger(__name__)


@dataclass
class Dist:
    """This process's place in a (possibly) distributed run."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Dist:
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) <= 1:
        return Dist()
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend)
    d = Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    return d


def _to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def weights_digest(module: nn.Module) -> torch.Tensor:
    """Two numbers that any difference between copies of the weights changes (sum and weighted sum)."""
    flat = torch.cat([p.detach().double().flatten() for p in module.parameters()])
    w = torch.arange(1, flat.numel() + 1, dtype=torch.float64, device=flat.device) / flat.numel()
    return torch.stack([flat.sum(), (flat * w).sum()])


def lr_factor(step_in_stage: int, steps_per_epoch: int, cfg: TrainConfig) -> float:
    """The step schedule's factor on a stage's learning rate: x ``optim.lr_gamma`` every ``optim.lr_step_epochs``
    epochs, counted from the start of the stage (AF-SfMLearner restarts the schedule for each of its stages)."""
    epoch = step_in_stage // max(1, steps_per_epoch)
    return cfg.optim.lr_gamma ** (epoch // max(1, cfg.optim.lr_step_epochs))


class Loop:
    """Steps over a dataset for a number of steps with checkpoints, logs, resume and NaN checks."""

    def __init__(
        self,
        run_dir: Path,
        cfg: TrainConfig,
        d: Dist,
        device: torch.device,
        dataset: TripletDataset,
        tensorboard: bool = True,
        save_state: bool = True,
        progress: bool = True,
    ):
        """``save_state`` False: checkpoints hold the weights only (no ``name_state.pt``; nothing to resume,
        as for a per-video adaptation); ``progress`` False: no progress bar."""
        self.run_dir, self.cfg, self.d, self.device, self.dataset = run_dir, cfg, d, device, dataset
        self.ckpt_dir = run_dir / "checkpoints"
        self.save_state, self.progress = save_state, progress
        self.after_save: Callable[[], None] | None = None  # called after each checkpoint is written
        self.tb = None
        if d.main and tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(run_dir / "tb"))
            except ImportError:  # tensorboard is optional; log.jsonl always works
                logger.warning("tensorboard not installed: logging to log.jsonl only")

    def steps_per_epoch(self, batch_size: int) -> int:
        return max(1, len(self.dataset) // (batch_size * self.d.world))

    def batches(self, batch_size: int, start_step: int):
        """Yield (step, epoch, batch) from ``start_step`` on, deterministic in (seed, epoch): a resumed run
        sees exactly the batches the uninterrupted run would have seen."""
        spe = self.steps_per_epoch(batch_size)
        step = start_step
        while True:
            epoch = step // spe
            g = torch.Generator().manual_seed(self.cfg.seed * 100003 + epoch)
            perm = torch.randperm(len(self.dataset), generator=g)
            per_rank = perm[self.d.rank :: self.d.world][: spe * batch_size]
            self.dataset.set_epoch(epoch)
            for b in range(step - epoch * spe, spe):
                idx = per_rank[b * batch_size : (b + 1) * batch_size].tolist()
                samples = [self.dataset[i] for i in idx]
                batch = torch.utils.data.default_collate(samples)
                yield step, epoch, batch
                step += 1

    def log(self, prefix: str, step: int, values: dict, images: dict | None = None) -> None:
        if not self.d.main:
            return
        append_json_line(self.run_dir / "log.jsonl", {"stage": prefix, "step": step, **values})
        if self.tb is not None:
            for k, v in values.items():
                if isinstance(v, int | float):
                    self.tb.add_scalar(f"{prefix}/{k}", v, step)
            for k, im in (images or {}).items():
                self.tb.add_images(f"{prefix}/{k}", im, step)
            self.tb.flush()

    def run(
        self,
        name: str,
        step_module: nn.Module,
        params: list,
        total_steps: int,
        batch_size: int,
        lr: float,
        payload_fn,
        resume_ckpt: dict | None,
        first_step: int = 0,
        stage: str = "",
        on_step: Callable[[int], None] | None = None,
    ) -> int:
        """Train ``step_module`` from ``first_step`` (or the resumed step) to ``total_steps``.

        ``payload_fn()`` gives the model entries of a checkpoint. ``resume_ckpt`` restores the optimiser and
        scheduler (when it was written in the same ``stage``), the torch RNG and the step. ``on_step(n)`` runs
        after step n's update and logs (e.g. a held-out evaluation); the module is back in train mode after.
        """
        cfg = self.cfg
        wrapped = step_module
        if self.d.world > 1:
            wrapped = nn.parallel.DistributedDataParallel(
                step_module, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        optim = torch.optim.Adam(params, lr=lr, betas=cfg.optim.betas, weight_decay=cfg.optim.weight_decay)
        spe = self.steps_per_epoch(batch_size)

        sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda k: lr_factor(k, spe, cfg))
        start = first_step
        if resume_ckpt is not None:
            torch.set_rng_state(resume_ckpt["rng"]["torch"])
            start = max(first_step, int(resume_ckpt["step"]))
            if resume_ckpt.get("stage", "") == stage:
                optim.load_state_dict(resume_ckpt["optimizer"])
                sched.load_state_dict(resume_ckpt["scheduler"])
        if start >= total_steps:
            return start

        def save(step: int) -> None:
            if not self.d.main:
                return
            weights = {
                "kind": name,
                "stage": stage,
                "step": step,
                "epoch": step // spe,
                "config": config_to_dict(cfg),
                **payload_fn(),
            }
            # What a user keeps: the weights (name.pt, and the newest keep_last step snapshots); what a resume
            # needs on top, the optimiser, schedule and RNG, only in the latest full state (name_state.pt).
            save_checkpoint(self.ckpt_dir / f"{name}.pt", weights)
            if cfg.keep_last > 0:
                save_checkpoint(self.ckpt_dir / f"{name}-step{step:07d}.pt", weights)
            prune_checkpoints(self.ckpt_dir, name, cfg.keep_last)
            if self.save_state:
                save_checkpoint(
                    self.ckpt_dir / f"{name}_state.pt",
                    {
                        **weights,
                        "optimizer": optim.state_dict(),
                        "scheduler": sched.state_dict(),
                        "rng": {"torch": torch.get_rng_state()},
                    },
                )
            if self.after_save is not None:
                self.after_save()

        from tqdm import tqdm

        label = f"{name}:{stage}" if stage else name
        bar = tqdm(
            total=total_steps,
            initial=start,
            desc=label,
            disable=not (self.d.main and self.progress),
            dynamic_ncols=True,
            file=sys.stderr,
            mininterval=1.0,
        )
        t0 = time.perf_counter()
        done = start
        step_module.train()
        try:
            for step, epoch, batch in self.batches(batch_size, start):
                if step >= total_steps:
                    break
                loss = wrapped(_to(batch, self.device))
                if not torch.isfinite(loss):
                    raise TrainingError(
                        f"{label}: loss is {loss.item()} at step {step} (terms: {step_module.log}); stopping. "
                        f"The last good checkpoint is kept in {self.ckpt_dir}"
                    )
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.optim.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, cfg.optim.grad_clip)
                optim.step()
                sched.step()
                done = step + 1
                if self.d.main:
                    rate = (done - start) / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix(loss=f"{loss.item():.4f}", it_s=f"{rate:.2f}")
                    bar.update(1)
                if done % cfg.log_every == 0 or done == total_steps:
                    self.log(
                        label,
                        done,
                        {
                            **step_module.log,
                            "loss": float(loss.detach()),
                            "lr": optim.param_groups[0]["lr"],
                            "epoch": epoch,
                        },
                    )
                if done % cfg.checkpoint_every == 0 or done == total_steps:
                    save(done)
                if on_step is not None:
                    on_step(done)
                    step_module.train()
        finally:  # also on Ctrl-C: the bar ends its line before the message that follows
            bar.close()
        return done


# ----------------------------------------------------------------------------------------------------------
def total_steps(epochs: int, max_steps: int, spe: int) -> int:
    steps = epochs * spe
    return min(steps, max_steps) if max_steps > 0 else steps
