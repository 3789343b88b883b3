"""Guide searches of many lanes run only for their real segments (``planner.batch.searches``)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from planner_fixtures import EGO, forest_set, index

from jaxfly.planner import ego, rounds
from jaxfly.planner.batch import searches
from jaxfly.planner.config import selecting
from jaxfly.planner.occupancy import OccupancyGrid


def _fn(i: jax.Array) -> tuple:
    x = i.astype(jnp.float32)
    return jnp.sin(x) + 2.0, jnp.stack([x, x * x + 1.0])


@pytest.mark.parametrize("chunk", [1, 3, 7, 40])
def test_compact_map_equals_vmap_at_the_real_indices(chunk: int) -> None:
    real = jax.random.bernoulli(jax.random.PRNGKey(3), 0.3, (23,)).at[22].set(True)
    got = jax.jit(lambda r: searches.compact_map(_fn, r, chunk))(real)
    want = jax.vmap(_fn)(jnp.arange(23))
    mask = np.asarray(real)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(g)[mask], np.asarray(w)[mask])
        np.testing.assert_array_equal(np.asarray(g)[~mask], 0.0)  # _fn is never 0


def test_compact_map_with_nothing_real_is_zeros() -> None:
    got = searches.compact_map(_fn, jnp.zeros(5, bool), 2)
    assert all(np.all(np.asarray(x) == 0.0) for x in got)


def _first_rounds(count: int) -> tuple:
    """Mid forests' problems (with maps) and their rounds before the first round."""
    cfg = selecting(EGO)
    _, grids, requests = forest_set("mid", count, 7)

    @jax.jit  # op by op, the vmapped preparation takes ~4x as long to dispatch as to compile
    def first(grids: OccupancyGrid, requests: ego.PlanRequest) -> tuple:
        prep = jax.vmap(lambda g, r: ego.prepare(cfg, g, r))(grids, requests)
        st = jax.vmap(lambda p, s: rounds.initial_rounds(cfg, p, s))(prep.problem, prep.spline)
        return prep.problem, st

    return (cfg, *first(grids, requests))


def test_lane_searches_give_each_lanes_own_pairs() -> None:
    # Lanes 0 and 5 do not begin a round; a pass holds a tenth of the slots, so several run.
    cfg, problems, st = _first_rounds(8)
    begin = jnp.ones(8, bool).at[0].set(False).at[5].set(False)
    _, _, real = jax.vmap(rounds.round_searches)(st)
    assert int(jnp.sum(real[begin])) >= 4  # the forests collide: there is something to search

    def run(st: rounds.Rounds) -> tuple:
        found = searches.lane_searches(cfg, lambda i: index(problems, i), st, begin, 0.1)
        begun_own = jax.vmap(lambda p, s: rounds.begin_round(cfg, p, s)[0])(problems, st)
        begun = jax.vmap(lambda p, s, f: rounds.begin_round(cfg, p, s, None, f)[0])(
            problems, st, found
        )
        return found, begun_own, begun

    (_, _, has), begun_own, begun = jax.jit(run)(st)
    assert not np.any(np.asarray(has)[~np.asarray(begin)])
    for i in np.flatnonzero(np.asarray(begin)):
        for got, want in zip(index(begun.pairs, i), index(begun_own.pairs, i), strict=True):
            np.testing.assert_allclose(got, want, atol=1e-6)
