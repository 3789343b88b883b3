"""RAPTOR flies EGO-Planner trajectories through a random forest, replanning as it goes.

The map is built from the scene's primitives (the simulated depth camera is not wired in yet);
the loop is :mod:`jaxfly.stack.flight` (FSM -> bridge -> policy -> l2f dynamics, 100 Hz). Writes a
PNG of the planned trajectories against the flown path and prints a summary.

    python scripts/fly_forest.py --out out/fly_forest.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly import compile_cache
from jaxfly.dynamics import get_preset, hover_state
from jaxfly.planner import Report, bspline, forest, occupancy
from jaxfly.policy import get_policy
from jaxfly.stack import flight
from jaxfly.world import geometry
from jaxfly.world.forest import DENSITIES, random_forest

CHUNK = 100  # ticks per jitted call (1 s)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--seconds", type=int, default=20)
    p.add_argument("--policy", default="raptor", help="raptor or cascade")
    p.add_argument("--airframe", default="crazyflie", help="a jaxfly.dynamics preset")
    p.add_argument("--out", default="out/fly_forest.png")
    p.add_argument(
        "--compile-cache", default=None, help="compiled programs kept here (jaxfly's; off: none)"
    )
    return p.parse_args(argv)


def fly(args: argparse.Namespace) -> dict:
    """Runs the flight; returns numpy traces and the scene."""
    start, goal = jnp.array([0.0, 0.0, 1.0]), jnp.array([14.0, 0.5, 1.0])
    spec = dataclasses.replace(DENSITIES["mid"], n_cylinders=16, x_range=(1.5, 12.5))
    sc = random_forest(jax.random.PRNGKey(args.seed), spec, jnp.stack([start, goal]))
    map_cfg = dataclasses.replace(forest.FOREST_MAP, shape=(180, 80, 30))
    grid = occupancy.grid_from_scene(map_cfg, sc, jnp.asarray(forest.FOREST_ORIGIN))
    airframe = get_preset(args.airframe)
    policy, shared = get_policy(args.policy)
    params = policy.bind(policy.config, shared, airframe)
    cfg = flight.FlightConfig()
    carry = flight.init(
        cfg, policy, params, airframe, hover_state(airframe, start), jax.random.PRNGKey(0)
    )
    run = jax.jit(
        lambda c, new: flight.advance(cfg, policy, params, airframe, c, grid, goal, new, CHUNK)
    )
    traces = []
    for second in range(args.seconds):
        carry, trace = run(carry, jnp.asarray(second == 0))
        traces.append(jax.tree_util.tree_map(np.asarray, trace))
        if np.any(trace.report != Report.NONE):
            break
    trace = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *traces)
    return {"trace": trace, "scene": sc, "start": np.asarray(start), "goal": np.asarray(goal)}


def summarize(result: dict) -> dict:
    """Goal reached, time, clearance, tracking error, plans."""
    tr = result["trace"]
    done = np.flatnonzero(tr.report == Report.DONE)
    clearance = np.asarray(geometry.distances(result["scene"], jnp.asarray(tr.position)))
    tracking = np.linalg.norm(tr.position - tr.setpoint, axis=1)
    return {
        "report": Report(int(tr.report[tr.report != 0][0])).name if np.any(tr.report) else "NONE",
        "time_s": float((done[0] + 1) * 0.01) if done.size else None,
        "final_error_m": float(np.linalg.norm(tr.position[-1] - result["goal"])),
        "min_clearance_m": float(clearance.min()),
        "tracking_error_mean_m": float(tracking.mean()),
        "tracking_error_max_m": float(tracking.max()),
        "trajectories": int(tr.new_trajectory.sum()),
    }


def plot(result: dict, path: str) -> None:
    """Top and side views: obstacles, every planned trajectory, the flown path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr, sc = result["trace"], result["scene"]
    fig, (top, side) = plt.subplots(2, 1, figsize=(10, 7), gridspec_kw={"height_ratios": [3, 1]})
    for c, ok in zip(np.asarray(sc.cylinders), np.asarray(sc.cylinder_mask), strict=True):
        if ok:
            top.add_patch(plt.Circle(c[:2], c[2], color="0.6"))
    for b, ok in zip(np.asarray(sc.boxes), np.asarray(sc.box_mask), strict=True):
        if ok:
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * b[3:5]
            rot = np.array([[np.cos(b[6]), -np.sin(b[6])], [np.sin(b[6]), np.cos(b[6])]])
            top.add_patch(plt.Polygon(corners @ rot.T + b[:2], color="0.4"))
    for k in np.flatnonzero(tr.new_trajectory):
        sp = jax.tree_util.tree_map(lambda x, k=k: x[k], tr.trajectory)
        pts = np.asarray(bspline.sample(sp, jnp.linspace(0.0, 1.0, 200) * sp.duration))
        label = "planned" if k == np.flatnonzero(tr.new_trajectory)[0] else None
        top.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=0.8, alpha=0.6, label=label)
        side.plot(pts[:, 0], pts[:, 2], color="tab:blue", lw=0.8, alpha=0.6)
    top.plot(tr.position[:, 0], tr.position[:, 1], color="tab:orange", lw=1.8, label="flown")
    side.plot(tr.position[:, 0], tr.position[:, 2], color="tab:orange", lw=1.8)
    for ax in (top, side):
        ax.plot(*result["start"][[0, 1 if ax is top else 2]], "o", color="tab:green")
        ax.plot(*result["goal"][[0, 1 if ax is top else 2]], "*", color="k", ms=12)
    top.set_aspect("equal")
    top.set_ylabel("y [m]")
    top.legend(loc="upper left")
    side.set_xlabel("x [m]")
    side.set_ylabel("z [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=130)


def main(argv: list[str] | None = None) -> dict:
    """Flies, plots, prints the summary as JSON and returns it."""
    args = parse(argv)
    compile_cache.configure(args.compile_cache)  # a second run loads the planner and the loop
    result = fly(args)
    summary = summarize(result)
    plot(result, args.out)
    print(json.dumps(summary, indent=2))
    return summary


if __name__ == "__main__":
    main()
