"""``jaxfly train``: train a hover policy with brax's PPO on jaxfly, then sweep it.

    jaxfly train --airframes nominal --timesteps 6000000 --out out/train
    jaxfly sweep --policy raptor,out/train --out out/trained_vs_raptor

writes ``policy.json``, ``params.msgpack`` and ``curve.png`` into ``--out``
(:mod:`jaxfly.sim.train`, docs/policies.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

AIRFRAMES = ("nominal", "raptor")  # jaxfly.sim.train.AIRFRAMES, named without importing it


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


def add_training_arguments(p: argparse.ArgumentParser) -> None:
    """The PPO run's options (``jaxfly train`` and ``jaxfly bench train`` share them)."""
    p.add_argument(
        "--airframes",
        default="nominal",
        help=f"one of {', '.join(AIRFRAMES)}: one Crazyflie, or RAPTOR's randomisation ranges",
    )
    p.add_argument("--timesteps", type=int, default=6_000_000, help="environment steps (6e6)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (0)")
    p.add_argument("--num-envs", type=int, default=256, help="parallel environments (256)")
    p.add_argument("--batch-size", type=int, default=256, help="PPO batch size (256)")
    p.add_argument("--minibatches", type=int, default=8, help="PPO minibatches (8)")
    p.add_argument("--unroll", type=int, default=20, help="PPO unroll length (20)")
    p.add_argument("--episode-length", type=int, default=500, help="steps per episode (500)")
    p.add_argument("--evals", type=int, default=10, help="points of the training curve (10)")
    p.add_argument(
        "--history",
        type=int,
        default=None,
        help="past (observation, command) pairs the network reads (0 nominal, 8 raptor)",
    )


def config_from(args: argparse.Namespace) -> Any:
    """The :class:`jaxfly.sim.train.TrainConfig` of parsed training options."""
    from jaxfly.sim import train

    return train.TrainConfig(
        airframes=args.airframes,
        timesteps=args.timesteps,
        seed=args.seed,
        num_envs=args.num_envs,
        batch_size=args.batch_size,
        num_minibatches=args.minibatches,
        unroll_length=args.unroll,
        episode_length=args.episode_length,
        num_evals=args.evals,
        history=args.history,
    )


def run(args: argparse.Namespace) -> int:
    """Trains, writes the policy folder and prints where it went."""
    from tqdm import tqdm

    from jaxfly.sim import train

    cfg = config_from(args)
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
