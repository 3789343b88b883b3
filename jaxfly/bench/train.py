"""Time and environment steps to a hover policy that flies the recover sweep (brax's PPO).

``jaxfly bench train`` trains brax's PPO (:mod:`jaxfly.sim.train`) and, at each of its
evaluation points, flies the parameters it has so far through the ``recover`` scenario on
``--eval-airframes`` airframes: nominal Crazyflies (``--airframes nominal``, each from its own
random initial state) or airframes drawn from RAPTOR's ranges (``--airframes raptor``), the same
episodes at every point. RAPTOR flies the same episodes in the same run: the anchor. The report
gives the curve (environment steps, training wall time, success), the first point at or above
``--target`` and its steps and wall time, compilation included and apart (JAX's compile
events during training), and the trained policy's success as a share of RAPTOR's.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from jaxfly import compile_cache
from jaxfly.bench.common import device_description, print_table, write_report
from jaxfly.dynamics import Airframe, crazyflie
from jaxfly.dynamics.backends import get_backend
from jaxfly.policy import trained
from jaxfly.policy.registry import get_policy
from jaxfly.sim import rollout, train, train_options
from jaxfly.sim.metrics import summarize
from jaxfly.sim.scenarios import get_scenario
from jaxfly.sim.sweep import SweepConfig, run_episodes, sample_problem

# JAX's compile stages (jax._src.dispatch): tracing, lowering to MLIR, the backend's compile.
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options."""
    train_options.add_training_arguments(parser)
    parser.add_argument(
        "--eval-airframes", type=int, default=1024, help="airframes of each sweep (1024)"
    )
    parser.add_argument("--target", type=float, default=0.95, help="success to reach (0.95)")
    parser.add_argument(
        "--target-of-raptor",
        type=float,
        default=None,
        metavar="SHARE",
        help="success to reach as a share of RAPTOR's on the same episodes (e.g. 0.9); "
        "replaces --target",
    )
    parser.add_argument("--json", default=None, help="write the JSON report here")
    parser.add_argument(
        "--out", type=Path, default=None, help="also write the trained policy's folder here"
    )


# The sweep's figures kept at each point of the curve.
POINT_METRICS = ("success_rate", "crash_rate", "pos_err_median_m", "pos_err_p90_m")


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f} m"


@contextlib.contextmanager
def compile_clock() -> Iterator[list[float]]:
    """Sums JAX's compile time while open: a one-element list, the seconds so far."""
    total = [0.0]

    def listen(event: str, duration_s: float, **_: Any) -> None:
        if event in COMPILE_EVENTS:
            total[0] += duration_s

    monitoring.register_event_duration_secs_listener(listen)
    try:
        yield total
    finally:
        monitoring.unregister_event_duration_listener(listen)


def eval_problem(airframes: str, n: int, seed: int) -> tuple[Airframe, Any]:
    """Host airframes (N,) and initial states (N, 1) of the recover sweep.

    Raises:
        ValueError: For an unknown ``airframes`` or ``n`` < 1.
    """
    if airframes not in train.AIRFRAMES:
        raise ValueError(f"--airframes {airframes!r}: choose from {', '.join(train.AIRFRAMES)}")
    scenario = get_scenario("recover")
    if airframes == "raptor":
        return sample_problem(SweepConfig(airframes=n, seed=seed), scenario)
    if n < 1:
        raise ValueError(f"--eval-airframes must be >= 1, got {n}")
    one = crazyflie()
    fleet = jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), one)
    keys = jax.random.split(jax.random.key(seed), n)
    draw = jax.vmap(lambda key: rollout.initial_state(key, scenario, one))
    states = jax.jit(draw)(keys)
    to_host = lambda tree: jax.tree.map(np.asarray, tree)  # noqa: E731
    return to_host(fleet), jax.tree.map(lambda x: x[:, None], to_host(states))


def sweep_summary(policy: Any, shared: Any, problem: tuple[Airframe, Any]) -> dict[str, Any]:
    """The recover sweep's success and crash rates and error percentiles on the problem."""
    scenario = get_scenario("recover")
    run = run_episodes(policy, shared, get_backend("analytic"), scenario, *problem)
    return summarize({k: v[:, 0] for k, v in run.episodes.items()}, scenario)


def measure(
    cfg: train.TrainConfig,
    eval_airframes: int,
    target: float,
    target_of_raptor: float | None = None,
    out: Path | None = None,
) -> dict[str, Any]:
    """Trains with a sweep at every evaluation point; the report (see the module docstring).

    Args:
        cfg: The training run.
        eval_airframes: Airframes of each sweep.
        target: Success rate to reach.
        target_of_raptor: When given, the target is this share of RAPTOR's success on the
            same episodes (``target`` is then ignored).
        out: When given, the trained policy's folder is written there (``jaxfly train``'s).

    Raises:
        ValueError: For a ``target_of_raptor`` that is not positive.
    """
    if target_of_raptor is not None and target_of_raptor <= 0:
        raise ValueError(f"--target-of-raptor must be > 0, got {target_of_raptor}")
    problem = eval_problem(cfg.airframes, eval_airframes, cfg.seed)
    raptor = float(sweep_summary(*get_policy("raptor"), problem)["success_rate"])
    if target_of_raptor is not None:
        target = target_of_raptor * raptor
    policy = trained.make_policy(train.network(cfg))
    curve: list[dict[str, Any]] = []
    spent = {"eval_s": 0.0, "eval_compile_s": 0.0}
    with compile_clock() as compiled:
        t0 = time.perf_counter()

        def on_params(steps: int, params: tuple[Any, Any]) -> None:
            # The sweeps' time is taken out: the curve shows the training's own wall time
            # (brax's run, its own evaluations included) and its own compile time.
            t_in, c_in = time.perf_counter(), compiled[0]
            flown = sweep_summary(policy, params, problem)
            point = {
                "env_steps": steps,
                "train_wall_s": t_in - t0 - spent["eval_s"],
                "train_compile_s": c_in - spent["eval_compile_s"],
                **{key: flown[key] for key in POINT_METRICS},
            }
            spent["eval_s"] += time.perf_counter() - t_in
            spent["eval_compile_s"] += compiled[0] - c_in
            curve.append(point)
            # One line per point as it comes, so a long run shows where it stands.
            print(
                f"{steps:>13,d} steps  {point['train_wall_s']:8.1f} s  "
                f"success {point['success_rate']:.3f} (RAPTOR {raptor:.3f})  "
                f"crash {point['crash_rate']:.3f}  "
                f"median error {_metres(point['pos_err_median_m'])}",
                flush=True,
            )

        result = train.train(cfg, on_params=on_params)
    if out is not None:
        train.write(result, cfg, out)
    first = next((p for p in curve if p["success_rate"] >= target), None)
    final = curve[-1]["success_rate"] if curve else None
    return {
        "benchmark": "train",
        "device": device_description(),
        "compile_cache": compile_cache.in_use(),
        "airframes": cfg.airframes,
        "timesteps": cfg.timesteps,
        "num_envs": cfg.num_envs,
        "seed": cfg.seed,
        "eval_airframes": eval_airframes,
        "target": target,
        "target_of_raptor": target_of_raptor,
        "reached": first is not None,
        "steps_to_target": first["env_steps"] if first else None,
        "wall_to_target_s": first["train_wall_s"] if first else None,
        "compile_to_target_s": first["train_compile_s"] if first else None,
        "train_wall_s": result.wall_s - spent["eval_s"],
        "final_success_rate": final,
        "raptor_success_rate": raptor,
        "share_of_raptor": final / raptor if final is not None and raptor > 0 else None,
        "curve": curve,
    }


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark, prints the curve and the verdict, writes the JSON report."""
    report = measure(
        train.config_for(args.airframes, **train_options.overrides_from(args)),
        args.eval_airframes,
        args.target,
        args.target_of_raptor,
        args.out,
    )
    print_table(report["curve"], ["env_steps", "train_wall_s", "train_compile_s", "success_rate"])
    print_table(
        [report],
        [
            "airframes",
            "reached",
            "steps_to_target",
            "wall_to_target_s",
            "compile_to_target_s",
            "final_success_rate",
            "raptor_success_rate",
            "share_of_raptor",
        ],
    )
    write_report(args.json, report)
    return 0
