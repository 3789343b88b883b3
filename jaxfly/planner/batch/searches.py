"""The guide-path searches of many lanes' round changes, run only for the real segments.

Under ``vmap`` a round change searches every segment slot of every lane it handles (a lane has
``max_segments`` slots, the change a quarter of the batch's lanes), whether or not the slot
holds a segment: the skip a single plan takes (:func:`jaxfly.planner.guide.pairs_for_segments`)
becomes a select. On forests a fifth of those slots are real (2,048 mid problems on 256 lanes:
15,452 of 75,776 slots over 158 changes; a third of the lanes need no search at all, and a lane
that does has 1.2 segments on average). :func:`lane_searches` gathers the real slots and
searches them in fixed-size passes instead, as many passes as a change needs, so a change pays
for its segments, not for its slots.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax import lax

from jaxfly.planner import guide, rounds
from jaxfly.planner.config import EgoConfig


def compact_map(fn: Callable[[jax.Array], tuple], real: jax.Array, chunk: int) -> tuple:
    """``vmap(fn)`` over the indices where ``real`` holds, ``chunk`` at a time; zeros elsewhere.

    Args:
        fn: Maps one flat index (a traced int32 scalar) to a pytree of arrays.
        real: Bool (K,): the indices to run.
        chunk: Indices per pass; the loop makes ``ceil(sum(real) / chunk)`` passes.

    Returns:
        ``fn``'s pytree with a leading axis K: ``fn(i)`` at the real indices, zeros elsewhere.
    """
    size = real.shape[0]
    chunk = max(1, min(chunk, size))
    padded = math.ceil(size / chunk) * chunk
    # The real indices first, in order; `size` (out of range) fills the rest.
    order = jnp.nonzero(real, size=padded, fill_value=size)[0].astype(jnp.int32)
    count = jnp.sum(real, dtype=jnp.int32)
    shapes = jax.eval_shape(fn, jnp.asarray(0, jnp.int32))
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros((size, *s.shape), s.dtype), shapes)

    def one_pass(c: tuple) -> tuple:
        start, out = c
        idx = lax.dynamic_slice(order, (start,), (chunk,))
        got = jax.vmap(fn)(jnp.minimum(idx, size - 1))
        # Fillers (idx == size) are out of range and dropped.
        out = jax.tree_util.tree_map(lambda o, x: o.at[idx].set(x, mode="drop"), out, got)
        return start + chunk, out

    _, out = lax.while_loop(lambda c: c[0] < count, one_pass, (jnp.asarray(0, jnp.int32), zeros))
    return out


def lane_searches(
    cfg: EgoConfig,
    problem_of: Callable[[jax.Array], rounds.Problem],
    st: rounds.Rounds,
    begin: jax.Array,
    fraction: float,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The per-slot pairs of :func:`jaxfly.planner.rounds.begin_round` for a batch of lanes.

    Args:
        cfg: Planner configuration.
        problem_of: Lane index -> that lane's problem (with its maps).
        st: The lanes' rounds about to begin (leading lane axis L).
        begin: Bool (L,): the lanes that begin a round (the others search nothing).
        fraction: Searches per pass as a fraction of the L x S slots (1 searches every slot
            in one pass, as ``vmap`` would).

    Returns:
        ``(p, v, has)``: (L, S, N, 3), (L, S, N, 3), (L, S, N), the ``searched`` argument of
        ``begin_round`` for each lane.
    """
    segs, spans, real = jax.vmap(rounds.round_searches)(st)
    lanes, slots = real.shape
    real = real & begin[:, None]

    def search(i: jax.Array) -> tuple:
        lane, slot = i // slots, i % slots
        problem = problem_of(lane)
        return guide.segment_pairs(
            cfg,
            problem.grid,
            st.q[lane],
            segs[lane, slot],
            spans[lane, slot],
            jnp.asarray(True),
            st.short[lane],
            problem.coarse,
        )

    chunk = math.ceil(fraction * lanes * slots)
    p, v, has = compact_map(search, real.reshape(-1), chunk)
    unflat = lambda x: x.reshape(lanes, slots, *x.shape[1:])  # noqa: E731
    return unflat(p), unflat(v), unflat(has)
