"""EGO planner on seeded random forests: success, clearance, path ratio, latency, plans/s.

For each density a fixed set of ``--problems`` forest problems (start at x = 0, goal 7 m ahead,
inside EGO's 7.5 m horizon) is planned in batches of each ``--batch`` size with one jitted
``vmap(plan)``. Batch 1 gives the single-problem latency (median/p90 over the problems, after
compilation); larger batches give plans/s. Quality figures come from the exact distance to the
primitives along the trajectory, not from the planner's own grid.

JSON: ``{"device", "rows": [{"batch", "density", "problems", "success_rate", "clearance_min_m",
"path_ratio", "latency_ms_median", "latency_ms_p90", "plans_per_s", ...}], "config": {...}}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly import compile_cache, xla_cpu
from jaxfly.bench import plan_figures, plan_optax
from jaxfly.bench.common import device_description, parse_overrides
from jaxfly.bench.profile import kernel_profile
from jaxfly.planner import batch as flat
from jaxfly.planner import ego, forest
from jaxfly.planner.batch import BatchConfig, take
from jaxfly.planner.config import EgoConfig, EgoParameters
from jaxfly.world.forest import DENSITIES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Adds the benchmark's options."""
    parser.add_argument("--batch", default="1,256,4096", help="comma-separated batch sizes")
    parser.add_argument("--density", default="low,mid,high", help="comma-separated densities")
    parser.add_argument("--problems", type=int, default=1024, help="problems per density (>= 1000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="timed passes per batch size (> 1)")
    parser.add_argument("--json", default=None, help="write the report here")
    parser.add_argument(
        "--small-loops",
        choices=("on", "off"),
        default="on",
        help="XLA:CPU small while-loop hoisting (jaxfly.xla_cpu; on: as jaxfly onboard runs)",
    )
    parser.add_argument(
        "--dispatch",
        choices=("sync", "async"),
        default="sync",
        help="CPU dispatch: sync runs each call in the calling thread, as jaxfly onboard does"
        " (async hands it to JAX's worker threads: ~0.2 ms more per single plan on a 2-vCPU"
        " machine); no effect on GPU work",
    )
    parser.add_argument(
        "--batched",
        choices=("vmap", "flat"),
        default="vmap",
        help="batch > 1: vmap(plan) (lock-step), or planner.batch.plan_batch (one flat loop)",
    )
    parser.add_argument(
        "--lanes",
        type=int,
        default=0,
        help="--batched flat: problems in flight per call (0: the whole batch; fewer: lanes take"
        " problems from a work queue)",
    )
    parser.add_argument(
        "--maps",
        choices=("shared", "copies"),
        default="shared",
        help="--batched flat: the call reads the problem set's grids by index (plan_batch's"
        " grid_index: a tiled batch stores each grid once), or gets a copy of its problem's"
        " grid per request",
    )
    parser.add_argument(
        "--search-unroll",
        type=int,
        default=1,
        help="batch > 1: guarded wavefront steps per loop iteration (SolverOptions.search_unroll;"
        " the same plans for any value; a GPU waits for the host once per iteration)",
    )
    parser.add_argument(
        "--batch-config",
        default="",
        help="--batched flat: planner.batch.BatchConfig fields as name=value,... (e.g."
        " search_fraction=1.0; unset fields keep their defaults)",
    )
    parser.add_argument(
        "--planner-config",
        default="",
        help="planner.config.EgoConfig fields (numbers and flags) as name=value,... (e.g."
        " solver.refine_newton_steps=0 for EGO's refinement start; recorded in the JSON's config)",
    )
    parser.add_argument(
        "--solver-config",
        default="",
        help="planner.lbfgs.LbfgsConfig fields as name=value,..., applied to both stages'"
        " solvers (e.g. products=fused_reduce; recorded in the JSON's config)",
    )
    parser.add_argument(
        "--profile",
        action="store_true",
        help="also run one call per row under jax.profiler and report its device time per op"
        " (jaxfly.bench.profile; on a GPU, XLA_FLAGS=--xla_gpu_enable_command_buffer= names"
        " every kernel by its op)",
    )
    parser.add_argument(
        "--profile-top",
        type=int,
        default=25,
        help="ops --profile lists, by total time (0: every op, for taking a step apart offline)",
    )
    parser.add_argument(
        "--optax-problems",
        type=int,
        default=32,
        help="problems for the L-BFGS vs optax.lbfgs comparison (0: skip)",
    )


def problem_key(seed: int, density: str) -> int:
    """The integer PRNG key of a density's problem set.

    ``seed * 1000`` plus the density's place in ``DENSITIES`` (low 0, mid 1, high 2): keyed
    by the name, not by its place in ``--density``, so ``--density mid`` and ``--density
    low,mid,high`` time the same mid problems.
    """
    if density not in DENSITIES:
        raise ValueError(f"unknown density {density!r}: choose among {sorted(DENSITIES)}")
    return seed * 1000 + list(DENSITIES).index(density)


def _parse(args: argparse.Namespace) -> tuple[list[int], list[str]]:
    try:
        batches = [int(b) for b in args.batch.split(",") if b]
    except ValueError as err:
        raise ValueError(f"--batch must be comma-separated integers, got {args.batch!r}") from err
    densities = [d for d in args.density.split(",") if d]
    unknown = [d for d in densities if d not in DENSITIES]
    if unknown or not densities:
        raise ValueError(f"--density must be among {sorted(DENSITIES)}, got {args.density!r}")
    if not batches or min(batches) < 1 or args.problems < 1:
        raise ValueError("--batch sizes and --problems must be positive")
    if getattr(args, "lanes", 0) < 0:
        raise ValueError(f"--lanes must be >= 0 (0: the whole batch), got {args.lanes}")
    if getattr(args, "search_unroll", 1) < 1:
        raise ValueError(f"--search-unroll must be >= 1, got {args.search_unroll}")
    if getattr(args, "profile_top", 0) < 0:
        raise ValueError(f"--profile-top must be >= 0 (0: every op), got {args.profile_top}")
    if getattr(args, "batch_config", ""):
        batch_config(args)  # raises on a bad field or value
    if getattr(args, "solver_config", "") or getattr(args, "planner_config", ""):
        planner_config(args)
    return batches, densities


def batch_config(args: argparse.Namespace) -> BatchConfig:
    """``--batch-config`` applied to ``planner.batch.BatchConfig()``."""
    return parse_overrides(BatchConfig(), getattr(args, "batch_config", ""), "--batch-config")


def planner_config(args: argparse.Namespace) -> EgoConfig:
    """The bench's ``EgoConfig``: ``--planner-config``, then ``--solver-config`` on both stages."""
    # Single-shot problems: check the whole trajectory.
    cfg = EgoConfig(parameters=EgoParameters(check_fraction=1.0))
    cfg = parse_overrides(cfg, getattr(args, "planner_config", ""), "--planner-config")
    text = getattr(args, "solver_config", "")
    stages = {
        name: parse_overrides(getattr(cfg.solver, name), text, "--solver-config")
        for name in ("rebound", "refine")
    }
    solver = dataclasses.replace(cfg.solver, **stages)
    return dataclasses.replace(cfg, solver=solver).validate()


def _lanes(args: argparse.Namespace, problems: int) -> int:
    """``plan_batch``'s lanes for a call of ``problems``: ``--lanes``, 0 meaning one each."""
    return min(args.lanes, problems) if args.lanes > 0 else problems


def _chunks(count: int, batch: int) -> list:
    """Index chunks of ``batch`` problems covering the set (tiled when batch > count)."""
    reps = -(-batch // count)
    idx = np.concatenate([np.arange(count)] * reps)
    return [idx[i : i + batch] for i in range(0, len(idx) - batch + 1, batch)]


def _take(tree, idx):  # noqa: ANN001, ANN202
    # Imported here: jax must not load before run() has set the XLA:CPU flags.

    return take(tree, idx)


def _inputs(grids, requests, shared: bool):  # noqa: ANN001, ANN202
    """A function of problem indices ``idx`` giving the arguments of a call on them.

    (Their grids, their requests), or with ``shared`` (every grid, their requests, which grid
    each request plans on: ``plan_batch``'s ``grid_index``).
    """

    def of(idx):  # noqa: ANN001, ANN202
        if shared:
            return grids, _take(requests, idx), jnp.asarray(idx, jnp.int32)
        return _take(grids, idx), _take(requests, idx)

    return of


def _solve_all(batched, inputs, count: int):  # noqa: ANN001, ANN202
    """Plans every problem once (chunks of up to 256) for the quality figures."""
    size = min(count, 256)
    outs = []
    for start in range(0, count, size):
        idx = np.arange(start, min(start + size, count))
        idx = np.resize(idx, size)  # pad the last chunk to keep one compiled shape
        out = batched(*inputs(idx))
        out = out[0] if isinstance(out, tuple) else out  # plan_batch_with_steps: (result, steps)
        outs.append(_take(out, np.arange(min(size, count - start))))
    return jax.tree_util.tree_map(lambda *x: np.concatenate(x), *outs)


def _timings(fn, inputs, chunks, repeats: int):  # noqa: ANN001, ANN202
    """Wall time per call of ``fn`` on each chunk (``inputs``), after one untimed call.

    Also returns each call's (cost evaluations, optimiser rounds), summed over its problems, and
    its batch steps when ``fn`` returns ``(result, steps)`` (``plan_batch_with_steps``).
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*inputs(chunks[0])))
    compile_s = time.perf_counter() - t0
    times, work, steps = [], [], []  # steps: (batch steps, lane steps, round changes) per call
    for _ in range(repeats):
        for c in chunks:
            args = jax.block_until_ready(inputs(c))
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
            if isinstance(out, tuple):
                out, n_steps = out
                steps.append(tuple(int(x) for x in n_steps))
            work.append((int(np.sum(out.evaluations)), int(np.sum(out.rounds))))
    return np.asarray(times), compile_s, np.asarray(work, float), np.asarray(steps, float)


def run(args: argparse.Namespace) -> int:
    """Runs the benchmark, prints a table, writes the JSON report."""
    batches, densities = _parse(args)

    small_loops = args.small_loops == "on" and xla_cpu.hoist_small_loops()
    # Before the first computation, like the small-loop setting (no effect once JAX has started).
    synchronous = args.dispatch == "sync" and xla_cpu.synchronous_dispatch()

    cfg = planner_config(args)
    single = jax.jit(lambda g, r: ego.plan(cfg, _take(g, 0), _take(r, 0)))
    shared = args.batched == "flat" and args.maps == "shared"
    # The same plans for any value.
    many = dataclasses.replace(
        cfg, solver=dataclasses.replace(cfg.solver, search_unroll=args.search_unroll)
    )
    batch_cfg = batch_config(args) if args.batched == "flat" else None  # the one recorded, too
    if args.batched == "flat":
        # Also returns the batch steps (the timed rows report them; _solve_all drops them).
        batched = jax.jit(
            lambda g, r, i=None: flat.plan_batch_with_steps(
                many, g, r, batch_cfg, lanes=_lanes(args, r.start.shape[0]), grid_index=i
            )
        )
    else:
        batched = jax.jit(jax.vmap(lambda g, r: ego.plan(many, g, r)))
    rows = []
    for density in densities:
        key = problem_key(args.seed, density)
        problems = forest.forest_problems(
            jax.random.PRNGKey(key), DENSITIES[density], args.problems
        )
        grids = jax.jit(jax.vmap(forest.forest_grid))(problems.scene)
        requests = jax.jit(jax.vmap(lambda s, g: ego.make_request(cfg, s, g)))(
            problems.start, problems.goal
        )
        quality = plan_figures.quality(
            problems, _solve_all(batched, _inputs(grids, requests, shared), args.problems)
        )
        for batch in batches:
            chunks = _chunks(args.problems, batch)
            fn = single if batch == 1 else batched
            inputs = _inputs(grids, requests, shared and batch > 1)
            repeats = 1 if batch == 1 else max(args.repeats, 1)
            times, compile_s, work, steps = _timings(fn, inputs, chunks, repeats)
            row = {
                "batch": batch,
                "density": density,
                "problems": args.problems,
                "problem_key": key,
                **quality,
                "latency_ms_median": float(np.median(times) * 1e3),
                "latency_ms_p90": float(np.percentile(times, 90) * 1e3),
                "plans_per_s": float(batch / np.median(times)),
                "compile_s": compile_s,
            }
            if batch == 1 and len(times) >= 3:
                row["time_breakdown"] = plan_figures.time_breakdown(times, work)
            if len(steps):
                row["steps"] = plan_figures.step_figures(times, work, steps, _lanes(args, batch))
            if args.profile:
                c = chunks[0]
                row["profile"] = kernel_profile(fn, *inputs(c), top=args.profile_top or None)
            rows.append(row)
            for line in (plan_figures.format_row(row), *plan_figures.detail_lines(row)):
                print(line, flush=True)
    report = {
        "device": device_description(),
        "compile_cache": compile_cache.in_use(),
        "rows": rows,
        "config": dataclasses.asdict(cfg),
        "xla_small_loops": small_loops,
        "synchronous_dispatch": synchronous,
        "batched": args.batched,
        "lanes": args.lanes,
        "maps": "shared" if shared else "copies",
        "search_unroll": args.search_unroll,
    }
    if batch_cfg is not None:
        report["batch_config"] = dataclasses.asdict(batch_cfg)
    if args.optax_problems > 0:
        problems = forest.forest_problems(
            jax.random.PRNGKey(problem_key(args.seed, densities[0])),
            DENSITIES[densities[0]],
            args.optax_problems,
        )
        requests = jax.vmap(lambda s, g: ego.make_request(cfg, s, g))(problems.start, problems.goal)
        report["solver_comparison"] = plan_optax.compare_optax(requests, cfg, args.optax_problems)
        cmp = report["solver_comparison"]
        print(
            f"L-BFGS, first rebound run: jaxfly {cmp['jaxfly']['time_ms_median']:.2f} ms "
            f"({cmp['jaxfly']['iterations_median']:.0f} it), optax.lbfgs "
            f"{cmp['optax']['time_ms_median']:.2f} ms ({cmp['optax']['iterations_median']:.0f} it)"
            f": optax/jaxfly = {cmp['optax_over_jaxfly_time']:.2f}"
        )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2, default=str)
    return 0
