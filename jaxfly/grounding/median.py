"""The exact median of masked positive readings, fast on XLA's CPU (the cell's depth readout)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

_INT32_MAX = 0x7FFFFFFF
_INF_BITS = 0x7F800000  # bit pattern of +inf: every positive finite float32 lies below it
_BISECTION_STEPS = 31  # ceil(log2(_INF_BITS)): pins one bit pattern exactly


def masked_median(values: jnp.ndarray, mask: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Exact median of the *positive* ``values[mask]`` (mean of the two middle ones, as numpy).

    Why not ``jnp.sort``: XLA's CPU sort of a 160 x 214 cell takes ~30 ms, 40x numpy. For positive
    floats the int32 bit pattern is ordered like the value, so the k-th smallest value is found
    exactly by bisection on the bit pattern, each step one vectorised count. A fixed-length
    ``fori_loop`` compiles about 3x faster on CPU than a data-dependent ``while_loop``.

    Args:
        values: readings; only positive finite ones may be selected by ``mask``.
        mask: which readings take part.

    Returns:
        (median, number of masked readings); the median is NaN when the mask is empty.
    """
    bits = jax.lax.bitcast_convert_type(values.astype(jnp.float32), jnp.int32).ravel()
    bits = jnp.where(mask.ravel(), bits, _INT32_MAX)  # excluded readings rank last
    count = jnp.sum(mask)
    rank = (count - 1) // 2 + 1  # the lower middle is the rank-th smallest

    def halve(_: int, bounds: tuple[jnp.ndarray, jnp.ndarray]) -> tuple[jnp.ndarray, jnp.ndarray]:
        lo, hi = bounds
        mid = lo + (hi - lo) // 2
        enough = jnp.sum(bits <= mid) >= rank
        return jnp.where(enough, lo, mid + 1), jnp.where(enough, mid, hi)

    start = (jnp.int32(0), jnp.int32(_INF_BITS))
    lower, _ = jax.lax.fori_loop(0, _BISECTION_STEPS, halve, start)
    # The upper middle equals the lower one unless the count is even and the lower is unique.
    next_up = jnp.min(jnp.where(bits > lower, bits, _INT32_MAX))
    upper = jnp.where(jnp.sum(bits <= lower) >= count // 2 + 1, lower, next_up)
    middle = jax.lax.bitcast_convert_type(jnp.stack([lower, upper]), jnp.float32)
    return jnp.where(count > 0, 0.5 * (middle[0] + middle[1]), jnp.nan), count
