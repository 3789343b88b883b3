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
so the test is one scalar and the round change a real branch. The maps stay in one stack, one
per grid however many problems share it, that the lanes read by index
(:mod:`jaxfly.planner.batch.shared_maps`); a lane holds only the small rest of its problem, so
changing or refilling lanes copies no map.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import ego, lbfgs, newton, rounds
from jaxfly.planner.batch import searches, shared_maps
from jaxfly.planner.batch.shared_maps import take, with_maps
from jaxfly.planner.config import EgoConfig, Status, selecting
from jaxfly.planner.occupancy import OccupancyGrid


@dataclasses.dataclass(frozen=True)
class BatchConfig:
    """When waiting lanes change round.

    Attributes:
        sync_fraction: Change rounds once this fraction of the unfinished lanes waits.
        max_wait: ... or once the first of them has waited this many steps.
        change_fraction: Most lanes one change handles, as a fraction of all lanes (more
            waiting lanes change at the next step). The change runs on these lanes only, so it
            costs this fraction of a change over the whole batch.
        tail_fraction: Once no problem is left to start and at most this fraction of the lanes
            is still planning, those lanes move onto a batch of that many lanes, whose steps
            cost less (the last, slowest plans of a batch otherwise keep every lane stepping
            for a fifth to a third of the steps). 1 never moves them.
        search_fraction: Guide-path searches per pass of a round change, as a fraction of its
            lanes' segment slots; a change with more real segments makes more passes
            (:mod:`jaxfly.planner.batch.searches`). 1 searches every slot in one pass.
        newton_fraction: Newton starts of rounds (``SolverOptions.rebound_newton_steps``,
            ``refine_newton_steps``) per pass of a round change, as a fraction of its lanes:
            only the lanes that begin a round run them, in as many passes as they need. 1 runs
            every lane in one.
    """

    sync_fraction: float = 0.25
    max_wait: int = 32
    change_fraction: float = 0.25
    tail_fraction: float = 0.125
    search_fraction: float = 0.3
    newton_fraction: float = 0.25

    def validate(self) -> None:
        """Raises ValueError for settings that cannot work."""
        if not 0.0 < self.sync_fraction <= 1.0:
            raise ValueError(f"sync_fraction must be in (0, 1], got {self.sync_fraction}")
        if self.max_wait < 1:
            raise ValueError(f"max_wait must be >= 1, got {self.max_wait}")
        if not 0.0 < self.change_fraction <= 1.0:
            raise ValueError(f"change_fraction must be in (0, 1], got {self.change_fraction}")
        if not 0.0 < self.tail_fraction <= 1.0:
            raise ValueError(f"tail_fraction must be in (0, 1], got {self.tail_fraction}")
        if not 0.0 < self.search_fraction <= 1.0:
            raise ValueError(f"search_fraction must be in (0, 1], got {self.search_fraction}")
        if not 0.0 < self.newton_fraction <= 1.0:
            raise ValueError(f"newton_fraction must be in (0, 1], got {self.newton_fraction}")


class _Lanes(NamedTuple):
    """What each lane holds (leading lane axis)."""

    problem: (
        rounds.Problem
    )  # without its maps (jaxfly.planner.batch.shared_maps): a few dozen numbers
    state: rounds.Rounds
    layout: tuple  # the state's pairs in the cost's layout (rounds.objective_layout)
    solver: lbfgs.SolverState
    pid: jax.Array  # index of the problem being planned (its maps' layer is in ``problem``)
    optimised: jax.Array  # that problem passed ego.prepare (its outcome is written when done)
    active: jax.Array  # False once the lane has no problem left


def _load(cfg: EgoConfig, maps: tuple, prep: ego.Prepared) -> tuple:
    """A lane's problem (without its maps) and rounds before its first round."""
    st = rounds.initial_rounds(cfg, with_maps(prep.problem, maps), prep.spline)
    return prep.problem, st._replace(done=prep.pre != Status.OK)


def _where(mask: jax.Array, a, b):  # noqa: ANN001, ANN202 - pytrees of lane-major arrays
    def pick(x: jax.Array, y: jax.Array) -> jax.Array:
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree_util.tree_map(pick, a, b)


def plan_batch(
    cfg: EgoConfig,
    grids: OccupancyGrid,
    requests: ego.PlanRequest,
    batch_cfg: BatchConfig = BatchConfig(),
    lanes: int | None = None,
    grid_index: jax.Array | None = None,
) -> ego.PlanResult:
    """Plans a batch (leading axis of ``requests``) like ``vmap(plan)``.

    Args:
        cfg: Planner configuration.
        grids: Inflated occupancy grids (leading axis G): one per request (G = P), or the
            few that ``grid_index`` picks from.
        requests: One request per problem (leading axis P).
        batch_cfg: When waiting lanes change round.
        lanes: Problems in flight at once (default: all P). With fewer lanes than problems,
            lanes take problems from a queue: lane i starts with problem i, and a lane that
            finishes its plan takes the next problem not yet started, so the batch pays about
            the mean problem rather than the worst (on an H100 an eighth of 65,536 problems
            and a 32nd of 1,048,576 did best: ``docs/benchmarks.md``).
        grid_index: Which of ``grids`` each request plans on (int, shape (P,)); by default
            request p plans on grid p. Every grid is stored and read once however many
            requests share it (:mod:`jaxfly.planner.batch.shared_maps`), so a sweep of many
            start/goal pairs through a few maps costs no copies of them. A traced index naming
            no grid makes that request ``INFEASIBLE``.

    Returns:
        The :class:`~jaxfly.planner.ego.PlanResult` of every problem (leading axis P).

    Raises:
        ValueError: For settings that cannot work (at trace time), grids that do not match
            the requests, or a concrete ``grid_index`` naming grids that do not exist.
    """
    return plan_batch_with_steps(cfg, grids, requests, batch_cfg, lanes, grid_index)[0]


class Steps(NamedTuple):
    """How long a :func:`plan_batch` call stepped.

    Attributes:
        steps: Batch steps (one cost evaluation per planning lane each), over all stages.
        lane_steps: Lanes times steps summed over the stages (the work a step's cost scales
            with); the evaluations done over it is the lane utilisation.
        changes: Round changes (each over at most ``change_fraction`` of the stage's lanes).
    """

    steps: jax.Array
    lane_steps: jax.Array
    changes: jax.Array


def plan_batch_with_steps(
    cfg: EgoConfig,
    grids: OccupancyGrid,
    requests: ego.PlanRequest,
    batch_cfg: BatchConfig = BatchConfig(),
    lanes: int | None = None,
    grid_index: jax.Array | None = None,
) -> tuple[ego.PlanResult, Steps]:
    """:func:`plan_batch` and how many batch steps it took (:class:`Steps`)."""
    cfg.validate()
    batch_cfg.validate()
    # Every lane is vmapped, so the rounds' conditionals run both branches anyway; as selects
    # they leave the shared maps unbroadcast (jaxfly.planner.numerics.branches).
    cfg = selecting(cfg)
    # Checked before anything runs: outside jit the preparation below runs op by op.
    total = int(requests.start.shape[0])
    lanes = total if lanes is None else lanes
    if not 1 <= lanes <= total:
        raise ValueError(f"lanes must be in [1, {total}] (the number of problems), got {lanes}")
    grid_index = shared_maps.checked_index(grids, total, grid_index)
    prep_small, maps = shared_maps.prepare(cfg, grids, requests, grid_index)

    first_pid = jnp.arange(lanes)
    first = take(prep_small, first_pid)
    p0, st0 = jax.vmap(lambda prep: _load(cfg, maps, prep))(first)
    found = _searches(cfg, batch_cfg, maps, p0, st0, jnp.ones(lanes, bool))
    st0, sv0 = jax.vmap(lambda p, s, f: rounds.begin_round(cfg, with_maps(p, maps), s, None, f))(
        p0, st0, found
    )
    layout0 = jax.vmap(rounds.objective_layout)(st0)
    lane0 = _Lanes(p0, st0, layout0, sv0, first_pid, first.pre == Status.OK, jnp.ones(lanes, bool))
    out0 = jax.vmap(lambda pr: ego.rejected_outcome(cfg, pr))(prep_small)
    zero = jnp.asarray(0, jnp.int32)
    body = _stepper(cfg, batch_cfg, maps, prep_small, total, lanes, loads=lanes < total)
    tail = max(1, math.ceil(batch_cfg.tail_fraction * lanes))

    def running(c: tuple) -> jax.Array:
        _, lane, _, _, queued, _ = c
        left = jnp.sum(lane.active)
        if tail >= lanes:
            return left > 0
        # The tail: nothing left to start and few lanes planning (they move to a smaller batch).
        return (left > 0) & ((queued < total) | (left > tail))

    steps, lane, waited, out, queued, changes = lax.while_loop(
        running, body, (zero, lane0, zero, out0, zero + lanes, zero)
    )
    lane_steps = steps * lanes
    if tail < lanes:
        # At most `tail` lanes are active here; inactive lanes fill the rest (they change nothing).
        idx = jnp.nonzero(lane.active, size=tail, fill_value=-1)[0]
        idx = jnp.where(idx >= 0, idx, jnp.argmin(lane.active))
        tail_body = _stepper(cfg, batch_cfg, maps, prep_small, total, tail, loads=False)
        tail_steps, _, _, out, _, tail_changes = lax.while_loop(
            lambda c: jnp.any(c[1].active),
            tail_body,
            (zero, take(lane, idx), waited, out, queued, zero),
        )
        steps, lane_steps = steps + tail_steps, lane_steps + tail_steps * tail
        changes = changes + tail_changes
    return ego.to_result(out), Steps(steps, lane_steps, changes)


def _searches(cfg, batch_cfg, maps, small, st, begin):  # noqa: ANN001, ANN202 - lanes
    """The lanes' guide searches for ``begin_round`` (:func:`searches.lane_searches`)."""

    def problem_of(lane: jax.Array) -> rounds.Problem:
        return with_maps(take(small, lane), maps)

    return searches.lane_searches(cfg, problem_of, st, begin, batch_cfg.search_fraction)


def _newton_starts(cfg, batch_cfg, small, st, begin):  # noqa: ANN001, ANN202 - lanes
    """``rounds.newton_start`` of the lanes that begin a round (others: zeros), or None.

    Under ``vmap`` every lane of a change would run the Newton steps (a select); lanes that
    finished without a problem to take, and the change's fillers, begin none, so only the
    beginning ones are gathered (:func:`searches.compact_map`).
    """
    if not newton.takes_steps(cfg):
        return None
    chunk = math.ceil(batch_cfg.newton_fraction * begin.shape[0])
    return searches.compact_map(
        lambda i: rounds.newton_start(cfg, small.n[i], take(st, i)), begin, chunk
    )


def _stepper(
    cfg: EgoConfig,
    batch_cfg: BatchConfig,
    maps: tuple,
    prep_small: ego.Prepared,
    total: int,
    lanes: int,
    loads: bool,
) -> Callable[[tuple], tuple]:
    """The batch loop's body for ``lanes`` lanes: one evaluation per lane, then maybe a change.

    ``loads``: finished lanes take the next problem from the queue (False where no problem is
    left to start, so the change carries no loading).
    """
    # A change handles this many waiting lanes (a sync needs about that many to be waiting).
    changing = min(lanes, max(1, math.ceil(batch_cfg.change_fraction * lanes)))

    def advance(
        small: rounds.Problem,
        st: rounds.Rounds,
        layout: tuple,
        sv: lbfgs.SolverState,
    ) -> lbfgs.SolverState:
        # A lane's round changes between steps, so its objective is rebuilt at every step.
        # Waiting lanes keep their state; their memory is left untouched inside the step, so
        # the select below skips it (it is most of the state).
        frozen = sv.done | st.done
        objective = rounds.objective(cfg, with_maps(small, maps), st, layout)
        stepped = rounds.solver_step(cfg, objective, sv, ~frozen)
        return _where(frozen, sv, stepped._replace(mem=sv.mem))._replace(mem=stepped.mem)

    def end_phase(small, st, sv, active):  # noqa: ANN001, ANN202 - one lane
        waiting = active & (sv.done | st.done)
        p = with_maps(small, maps)
        ended = _where(st.done, st, rounds.end_round(cfg, p, st, rounds.solver_result(sv)))
        return waiting, ended, waiting & ended.done

    def load_phase(lane, waiting, ended, refill, next_pid):  # noqa: ANN001, ANN202 - one lane
        small, st, _, _, pid, optimised, _ = lane
        if loads:
            next_prep = take(prep_small, next_pid)
            next_small, next_st = _load(cfg, maps, next_prep)
            small_new = _where(refill, next_small, small)
            pid_new = jnp.where(refill, next_pid, pid)
            next_ok = jnp.where(refill, next_prep.pre == Status.OK, optimised)
        else:  # no problem left to start: nothing to load
            small_new, pid_new, next_st, next_ok = small, pid, ended, optimised
        begin = waiting & (refill | ~ended.done)
        return small_new, pid_new, _where(refill, next_st, ended), next_ok, begin

    def begin_phase(lane, waiting, ended, finished, refill, loaded, begun, start):  # noqa: ANN001, ANN202
        small, st, _, sv, pid, optimised, active = lane  # one lane
        small_new, pid_new, _, next_ok, begin = loaded
        # A refilled lane starts from initial_rounds (no rebound), so its memory is dropped.
        fresh = rounds.start_round(cfg, with_maps(small_new, maps), begun, sv.mem, start)
        st_new = _where(begin, begun, _where(waiting, ended, st))
        sv_new = _where(begin, fresh, sv)
        write = finished & optimised
        still = active & ~(finished & ~refill)
        layout = rounds.objective_layout(st_new)
        lane = _Lanes(small_new, st_new, layout, sv_new, pid_new, next_ok, still)
        return lane, (write, pid, rounds.outcome(small, ended))

    def change_lanes(sub: _Lanes, queued: jax.Array) -> tuple:
        """The round change of a gathered set of lanes; ``queued``: the next unplanned problem.

        Lanes whose problem is finished take the next problems in the order they come (a work
        queue), so no lane is left with a fixed share of slow problems while others idle.
        """
        waiting, ended, finished = jax.vmap(end_phase)(
            sub.problem, sub.state, sub.solver, sub.active
        )
        next_pid = queued + jnp.cumsum(finished) - 1
        refill = finished & (next_pid < total)
        next_pid = jnp.clip(next_pid, 0, total - 1)
        loaded = jax.vmap(load_phase)(sub, waiting, ended, refill, next_pid)
        small, pid, st, _, begin = loaded
        found = _searches(cfg, batch_cfg, maps, small, st, begin)
        paired = jax.vmap(lambda sm, s, f: rounds.add_round_pairs(cfg, with_maps(sm, maps), s, f))(
            small, st, found
        )
        starts = _newton_starts(cfg, batch_cfg, small, paired, begin)
        new, out = jax.vmap(begin_phase)(
            sub, waiting, ended, finished, refill, loaded, paired, starts
        )
        return new, out, queued + jnp.sum(refill, dtype=queued.dtype)

    def body(c: tuple) -> tuple:
        k, lane, waited, out, queued, changes = c
        solver = jax.vmap(advance)(lane.problem, lane.state, lane.layout, lane.solver)
        lane = lane._replace(solver=solver)
        waiting = lane.active & (lane.solver.done | lane.state.done)
        waited = jnp.where(jnp.any(waiting), waited + 1, 0)
        enough = jnp.sum(waiting) >= batch_cfg.sync_fraction * jnp.maximum(jnp.sum(lane.active), 1)
        sync = jnp.any(waiting) & (enough | (waited >= batch_cfg.max_wait))

        def change(lane: _Lanes, out: tuple, queued: jax.Array, waiting: jax.Array) -> tuple:
            # Only the waiting lanes (up to `changing` of them) go through the round change:
            # under vmap every branch of it runs for every lane it is given, and it costs
            # about as much as a whole round of one plan (guide searches, pairs, refits).
            idx = jnp.nonzero(waiting, size=changing, fill_value=lanes)[0]
            sub = take(lane, jnp.minimum(idx, lanes - 1))
            sub = sub._replace(active=sub.active & (idx < lanes))  # fillers change nothing
            new, (write, at, done_outcome), queued = change_lanes(sub, queued)
            back = jnp.where(idx < lanes, idx, lanes)  # fillers: out of range, dropped
            lane = jax.tree_util.tree_map(
                lambda buf, x: buf.at[back].set(x, mode="drop"), lane, new
            )
            at = jnp.where(write, at, total)
            out = jax.tree_util.tree_map(
                lambda buf, x: buf.at[at].set(x, mode="drop"), out, done_outcome
            )
            return lane, out, queued

        def keep(lane: _Lanes, out: tuple, queued: jax.Array, _: jax.Array) -> tuple:
            return lane, out, queued

        lane, out, queued = lax.cond(sync, change, keep, lane, out, queued, waiting)
        changes = changes + sync.astype(changes.dtype)
        return k + 1, lane, jnp.where(sync, 0, waited), out, queued, changes

    return body
