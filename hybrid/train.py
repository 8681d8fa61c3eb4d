"""``python -m hybrid.train``: two-stage training (teacher, then student), on a laptop CPU or on GPUs.

    python -m hybrid.train --preset {paper,cpu,smoke} --data PATH [PATH ...] --out RUN_DIR
        [--stage {teacher,student,all}] [--config FILE] [--resume] [--set key=value ...]
        [--teacher CKPT] [--device {cuda,cpu,mps}]
    python -m hybrid.train --preset paper --dataset NAME ROOT [--split FILE] --out RUN_DIR ...

``--data`` takes sequence folders, videos, folders of sequence folders, and ``synthetic[:lumen|:surface]``
(sequences rendered on the fly; ``data.synth_sequences`` of ``data.synth_frames`` each); ``--dataset NAME ROOT``
adds a public dataset's training split (its split file with ``--split``; ``hybrid.data.datasets``). The same command
under ``torchrun --nproc_per_node N`` trains with DistributedDataParallel (NCCL on GPUs, gloo on CPU);
process 0 writes checkpoints and logs. The run directory's layout: ``hybrid.training.run``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hybrid.cli import run_command, setup_logging
from hybrid.config import PRESETS
from hybrid.data.datasets import DATASETS
from hybrid.training.run import STAGES, TrainOptions, run_training

EXAMPLES = """examples:
  python -m hybrid.train --preset cpu --data synthetic --out runs/cpu
  python -m hybrid.train --preset cpu --data synthetic clips/ --out runs/mine --set loss.cross_teaching=0.02
  python -m hybrid.train --out runs/cpu --data synthetic --resume --set optim.max_steps=2000
  python -m hybrid.train --preset paper --dataset scared /data/SCARED --split splits/scared/train_files.txt \\
      --out runs/scared
  torchrun --nproc_per_node 4 -m hybrid.train --preset paper --data SEQ1 SEQ2 --out runs/paper
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hybrid.train",
        description=__doc__.split("\n\n")[0],
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        help="paper (the paper's setting, for GPUs), cpu (128x96, about 30 minutes on 2 CPU cores), smoke "
        "(seconds, for tests); required for a new run, a resumed run keeps its own",
    )
    p.add_argument(
        "--data",
        nargs="+",
        default=[],
        metavar="PATH",
        help="sequence folders, videos, folders of them, or synthetic[:lumen|:surface] (rendered on the fly)",
    )
    p.add_argument(
        "--dataset",
        nargs=2,
        metavar=("NAME", "ROOT"),
        help=f"a public dataset ({', '.join(sorted(DATASETS))}) at ROOT; with or instead of --data",
    )
    p.add_argument(
        "--split", type=Path, metavar="FILE", help="--dataset's training split file (default: its own)"
    )
    p.add_argument("--out", required=True, type=Path, help="run folder (a new one, or one to --resume)")
    p.add_argument(
        "--stage",
        choices=STAGES,
        default="all",
        help="teacher (the single-frame teacher), student (needs a trained teacher), or all (default)",
    )
    p.add_argument("--config", metavar="FILE", help="TOML file overlaid on the preset")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the run in --out (only a folder this tool wrote)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config key, e.g. --set loss.smoothness=0.001 (repeatable)",
    )
    p.add_argument(
        "--teacher",
        type=Path,
        metavar="CKPT",
        help="teacher weights for --stage student (default: RUN's own)",
    )
    p.add_argument("--device", choices=["cuda", "cpu", "mps"], help="default: cuda, then mps, then cpu")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.data and not args.dataset:
        parser.error("give the training data: --data PATH [PATH ...] and/or --dataset NAME ROOT")
    setup_logging()
    opts = TrainOptions(
        data=args.data,
        out=args.out,
        preset=args.preset,
        stage=args.stage,
        config_file=args.config,
        overrides=args.overrides,
        resume=args.resume,
        overwrite=args.overwrite,
        teacher=args.teacher,
        device=args.device,
        dataset=tuple(args.dataset) if args.dataset else None,
        split=args.split,
    )

    def body() -> int:
        run_training(opts)
        return 0

    return run_command(body, f"{args.out}: nothing was changed")


if __name__ == "__main__":
    sys.exit(main())
