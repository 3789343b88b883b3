"""The options of a PPO run on the command line (``jaxfly train`` and ``jaxfly bench train``).

Plain argparse and parsing, no JAX: the ``train`` command registers them for ``jaxfly --help``
without importing brax. :func:`overrides_from` gives the settings that were given, for
``jaxfly.sim.train.config_for(args.airframes, **overrides)``.
"""

from __future__ import annotations

import argparse
from typing import Any

AIRFRAMES = ("nominal", "raptor")  # jaxfly.sim.train.AIRFRAMES, named without importing brax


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
    # The options below default to the airframe set's preset (jaxfly.sim.train.PRESETS).
    p.add_argument("--updates", type=int, default=None, help="PPO epochs per batch (4)")
    p.add_argument("--learning-rate", type=float, default=None, help="Adam's step (3e-4)")
    p.add_argument("--entropy-cost", type=float, default=None, help="entropy bonus (1e-3)")
    p.add_argument("--discounting", type=float, default=None, help="discount factor (0.99)")
    p.add_argument(
        "--max-grad-norm",
        type=float,
        default=None,
        help="clip of the gradient's norm (none nominal, 1 raptor)",
    )
    p.add_argument(
        "--reward-weights",
        default=None,
        help="the task's weights of position^2, velocity^2, rates^2, tilt, action^2, "
        "comma-separated (1,0.1,0.02,0.5,0.01 nominal; 4,0.2,0.02,0.5,0.01 raptor)",
    )
    p.add_argument(
        "--policy-hidden",
        default=None,
        help="hidden layer sizes of the policy MLP, comma-separated (64,64 nominal, "
        "128,128 raptor)",
    )
    p.add_argument(
        "--history",
        type=int,
        default=None,
        help="past (observation, command) pairs the network reads (0 nominal, 8 raptor)",
    )


def overrides_from(args: argparse.Namespace) -> dict[str, Any]:
    """The settings given on the command line, as ``jaxfly.sim.train.config_for`` takes them.

    Options left out are not in the dict, so the airframe set's preset fills them.

    Raises:
        ValueError: For a malformed ``--reward-weights`` or ``--policy-hidden``.
    """
    given = {
        "timesteps": args.timesteps,
        "seed": args.seed,
        "num_envs": args.num_envs,
        "batch_size": args.batch_size,
        "num_minibatches": args.minibatches,
        "unroll_length": args.unroll,
        "episode_length": args.episode_length,
        "num_evals": args.evals,
        "num_updates_per_batch": args.updates,
        "learning_rate": args.learning_rate,
        "entropy_cost": args.entropy_cost,
        "discounting": args.discounting,
        "max_grad_norm": args.max_grad_norm,
        "reward_weights": reward_weights(args.reward_weights),
        "history": args.history,
        "policy_hidden": None if args.policy_hidden is None else hidden_sizes(args.policy_hidden),
    }
    return {k: v for k, v in given.items() if v is not None}


def reward_weights(text: str | None) -> tuple[float, ...] | None:
    """The five reward weights from ``"1,0.1,0.02,0.5,0.01"`` (None stays None).

    Raises:
        ValueError: Unless there are five non-negative numbers.
    """
    if text is None:
        return None
    try:
        weights = tuple(float(part) for part in text.split(","))
    except ValueError:
        weights = ()
    if len(weights) != 5 or min(weights) < 0:
        raise ValueError(
            f"--reward-weights {text!r}: give five non-negative numbers (position^2, "
            "velocity^2, rates^2, tilt, action^2), e.g. 1,0.1,0.02,0.5,0.01"
        )
    return weights


def hidden_sizes(text: str) -> tuple[int, ...]:
    """Layer sizes from ``"64,64"``.

    Raises:
        ValueError: For an entry that is not a positive integer.
    """
    try:
        sizes = tuple(int(part) for part in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise ValueError(f"--policy-hidden {text!r}: give positive integers, e.g. 64,64")
    return sizes
