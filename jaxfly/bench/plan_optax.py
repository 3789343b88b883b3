"""jaxfly's L-BFGS against ``optax.lbfgs`` on the planner's first rebound run (``bench plan``).

Why a comparison at all: ``jaxfly.planner.lbfgs`` is our own solver (its docstring says why
not optax's), so the bench keeps optax's as the reference it must match in iterations and final
cost and beat, or tie, in time.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import optax.tree_utils as otu

from jaxfly.planner import costs, ego, lbfgs, round_state
from jaxfly.planner.batch import take


def compare_optax(problems, cfg, count: int = 32) -> dict:  # noqa: ANN001
    """Our L-BFGS against ``optax.lbfgs`` (zoom line search) on EGO's first run.

    The objective is the rebound cost without collision pairs (smoothness + feasibility) from the
    initial spline of each problem, with the same fixed points, memory (16), iteration cap (200)
    and gradient tolerance; both get the objective through ``jax.value_and_grad``, so only the
    solvers differ. Returns median single-problem times, iterations and the final-cost ratio.
    """
    tol = cfg.solver.rebound.g_epsilon * (cfg.solver.gradient_scale or 1.0)

    def setup(req):  # noqa: ANN001, ANN202
        sp, _ = ego.initial_spline(cfg, req)
        free = costs.free_mask(sp.n, cfg.capacities.control_points)[:, None]
        pairs = round_state.empty_pairs(cfg, sp.ctrl.dtype)[:3]
        ref = jnp.zeros((cfg.capacities.control_points - 2, 3), sp.ctrl.dtype)

        def fun(x):  # noqa: ANN001, ANN202
            q = jnp.where(free, x, sp.ctrl)
            return costs.combined_cost(
                q,
                sp.n,
                sp.dt,
                pairs,
                ref,
                0.0,
                0.0,
                (cfg.parameters.lambda_smooth, cfg.parameters.lambda_feasibility),
                cfg.parameters.clearance,
                (cfg.parameters.max_vel, cfg.parameters.max_acc),
            )[0]

        return sp.ctrl, free, fun

    def ours(req):  # noqa: ANN001, ANN202
        x0, free, fun = setup(req)

        def value_and_aux(x):  # noqa: ANN001, ANN202 - minimize wants (value, aux)
            value = fun(x)
            return value, value

        vg = jax.value_and_grad(value_and_aux, has_aux=True)
        res = lbfgs.minimize(
            vg, x0, cfg.solver.rebound, variables=free, x_scale=cfg.solver.gradient_scale
        )
        return fun(res.x), res.iterations

    def theirs(req):  # noqa: ANN001, ANN202
        x0, _, fun = setup(req)
        opt = optax.lbfgs(memory_size=cfg.solver.rebound.memory)
        vg = optax.value_and_grad_from_state(fun)

        def step(carry):  # noqa: ANN001, ANN202
            x, state = carry
            value, grad = vg(x, state=state)
            updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=fun)
            return optax.apply_updates(x, updates), state

        def going(carry):  # noqa: ANN001, ANN202
            _, state = carry
            k = otu.tree_get(state, "count")
            err = otu.tree_norm(otu.tree_get(state, "grad"))
            return (k == 0) | ((k < cfg.solver.rebound.max_iterations) & (err >= tol))

        x, state = jax.lax.while_loop(going, step, (x0, opt.init(x0)))
        return fun(x), otu.tree_get(state, "count")

    out = {}
    for name, solver in (("jaxfly", ours), ("optax", theirs)):
        fn = jax.jit(solver)
        t0 = time.perf_counter()
        jax.block_until_ready(fn(take(problems, 0)))
        compile_s = time.perf_counter() - t0
        times, iters, values = [], [], []
        for i in range(count):
            req = take(problems, i)
            jax.block_until_ready(fn(req))
            t0 = time.perf_counter()
            value, its = jax.block_until_ready(fn(req))
            times.append(time.perf_counter() - t0)
            iters.append(int(its))
            values.append(float(value))
        out[name] = {
            "time_ms_median": float(np.median(times) * 1e3),
            "iterations_median": float(np.median(iters)),
            "cost_median": float(np.median(values)),
            "compile_s": compile_s,
        }
    out["optax_over_jaxfly_time"] = out["optax"]["time_ms_median"] / out["jaxfly"]["time_ms_median"]
    return out
