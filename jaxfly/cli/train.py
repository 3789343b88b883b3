"""``jaxfly train``: train a hover policy with brax's PPO on jaxfly, then sweep it.

    jaxfly train --airframes nominal --timesteps 6000000 --out out/train
    jaxfly sweep --policy raptor,out/train --out out/trained_vs_raptor

writes ``policy.json``, ``params.msgpack`` and ``curve.png`` into ``--out``
(:mod:`jaxfly.sim.train`, docs/policies.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from jaxfly.sim.train_options import add_training_arguments, overrides_from


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``train`` subcommand."""
    p = subparsers.add_parser(
        "train",
        help="train a hover policy with brax's PPO (a folder jaxfly sweep --policy flies)",
        description=__doc__.splitlines()[0],
    )
    add_training_arguments(p)
    p.add_argument("--out", type=Path, default=Path("out/train"), help="output folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Trains, writes the policy folder and prints where it went."""
    from tqdm import tqdm

    from jaxfly.sim import train

    cfg = train.config_for(args.airframes, **overrides_from(args))
    bar = None if args.no_progress else tqdm(total=cfg.timesteps, desc="train PPO", unit="step")

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.update(done - bar.n)

    try:
        result = train.train(cfg, progress)
    finally:
        if bar is not None:
            bar.close()
    paths = train.write(result, cfg, args.out)
    steps, reward = result.curve[-1]
    print(
        f"trained {steps} environment steps in {result.wall_s:.1f} s (compile included), "
        f"last evaluation reward {reward:.3g}; wrote {', '.join(str(p) for p in paths)}"
    )
    return 0
