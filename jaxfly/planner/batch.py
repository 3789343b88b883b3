"""Many plans at once without lock-stepping their rounds: one flat loop of solver steps.

``jax.vmap(plan)`` turns each of the planner's loops into a loop that runs until its slowest lane
is done: a batch pays, round after round, the longest L-BFGS run of any lane, and waits for the
lane with the most rounds, so it costs the sum over rounds of the worst run (a few thousand
evaluations) where a median problem needs a few hundred. :func:`plan_batch` instead advances
every lane by one cost evaluation per step, whatever round it is in, and lets lanes whose solver
has finished change round together (``end_round`` then ``begin_round``, the planner's expensive
part: guide paths and pairs) only when enough of them are waiting, so a batch costs about its
slowest *problem*. The lanes run the same functions as :func:`jaxfly.planner.ego.plan`
(:mod:`jaxfly.planner.rounds`), so the plans are the same (up to float reassociation, as for
``vmap``).

The batch-level loop and its round-change test are written over the whole batch (not vmapped),
so the test is one scalar and the round change a real branch.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import ego, lbfgs, rounds
from jaxfly.planner.config import EgoConfig, Status
from jaxfly.planner.occupancy import OccupancyGrid


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """When waiting lanes change round.

    Attributes:
        sync_fraction: Change rounds once this fraction of the unfinished lanes waits.
        max_wait: ... or once the first of them has waited this many steps.
    """

    sync_fraction: float = 0.25
    max_wait: int = 32

    def validate(self) -> None:
        """Raises ValueError for settings that cannot work."""
        if not 0.0 < self.sync_fraction <= 1.0:
            raise ValueError(f"sync_fraction must be in (0, 1], got {self.sync_fraction}")
        if self.max_wait < 1:
            raise ValueError(f"max_wait must be >= 1, got {self.max_wait}")


def _where(mask: jax.Array, a, b):  # noqa: ANN001, ANN202 - pytrees of lane-major arrays
    def pick(x: jax.Array, y: jax.Array) -> jax.Array:
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree_util.tree_map(pick, a, b)


def plan_batch(
    cfg: EgoConfig,
    grids: OccupancyGrid,
    requests: ego.PlanRequest,
    batch_cfg: BatchConfig = BatchConfig(),
) -> ego.PlanResult:
    """Plans a batch (leading axis of ``grids`` and ``requests``) like ``vmap(plan)``.

    Returns:
        The :class:`~jaxfly.planner.ego.PlanResult` of every lane (leading batch axis).
    """
    return plan_batch_with_steps(cfg, grids, requests, batch_cfg)[0]


def plan_batch_with_steps(
    cfg: EgoConfig,
    grids: OccupancyGrid,
    requests: ego.PlanRequest,
    batch_cfg: BatchConfig = BatchConfig(),
) -> tuple[ego.PlanResult, jax.Array]:
    """:func:`plan_batch` and the number of batch steps (evaluations per lane) it took."""
    cfg.validate()
    batch_cfg.validate()
    prep = jax.vmap(lambda g, r: ego.prepare(cfg, g, r))(grids, requests)
    problem = prep.problem
    st0 = jax.vmap(lambda p, s: rounds.initial_rounds(cfg, p, s))(problem, prep.spline)
    st0 = st0._replace(done=prep.pre != Status.OK)
    st0, solver0 = jax.vmap(lambda p, s: rounds.begin_round(cfg, p, s))(problem, st0)
    shape = st0.q.shape[1:]

    def advance(p: rounds.Problem, st: rounds.Rounds, sv: lbfgs.SolverState) -> tuple:
        stepped = rounds.solver_step(cfg, p, st, sv)
        return _where(sv.done | st.done, sv, stepped)

    def change_round(p: rounds.Problem, st: rounds.Rounds, sv: lbfgs.SolverState) -> tuple:
        ended = rounds.end_round(cfg, p, st, lbfgs.result(sv, shape))
        begun, fresh = rounds.begin_round(cfg, p, ended)
        waiting = sv.done & ~st.done
        st_new = _where(waiting, _where(ended.done, ended, begun), st)
        sv_new = _where(waiting & ~ended.done, fresh, sv)
        return st_new, sv_new

    def cond(c: tuple) -> jax.Array:
        return jnp.any(~c[1].done)

    def body(c: tuple) -> tuple:
        k, st, sv, waited = c
        sv = jax.vmap(advance)(problem, st, sv)
        waiting = sv.done & ~st.done
        unfinished = jnp.maximum(jnp.sum(~st.done), 1)
        waited = jnp.where(jnp.any(waiting), waited + 1, 0)
        sync = (jnp.sum(waiting) >= batch_cfg.sync_fraction * unfinished) | (
            waited >= batch_cfg.max_wait
        )
        st, sv = lax.cond(
            sync & jnp.any(waiting),
            lambda: jax.vmap(change_round)(problem, st, sv),
            lambda: (st, sv),
        )
        return k + 1, st, sv, jnp.where(sync, 0, waited)

    zero = jnp.asarray(0, jnp.int32)
    steps, st, _, _ = lax.while_loop(cond, body, (zero, st0, solver0, zero))
    optimised = jax.vmap(rounds.outcome)(problem, st)
    rejected = jax.vmap(lambda pr: ego.rejected_outcome(cfg, pr))(prep)
    outcome = _where(prep.pre == Status.OK, optimised, rejected)
    return ego.to_result(outcome), steps
