"""The camera's fan of rays equals the one-ray functions of jaxfly.world.geometry, vmapped.

Reference: ``geometry.ray_hits`` / ``raycast_instance`` / ``raycast`` per ray (vmapped) on random
rays from random origins in every layout generator's scenes, including rays that start inside a
primitive, graze it or point straight up and down. Tolerance: HIT_RTOL on finite hit parameters
(a dot product written out as its sum rounds differently, and a near-tangent hit amplifies
that); the same misses but for at most GRAZING_SHARE of the ray-primitive pairs (a ray that
grazes a silhouette is decided by the last bit); the same first primitive and instance on every
ray without such a pair and without a near-tie (two primitives within TIE_RTOL of each other, as
where a chair's leg meets its seat).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.world import geometry, layouts, ray_fan

HIT_RTOL = 1e-4  # near-tangent hits (a small sqrt of the discriminant) lose digits in float32
TIE_RTOL = 1e-4
GRAZING_SHARE = 1e-4
RAYS = 2048
PER_RAY = (None, None, 0)  # vmap over the directions only


def _rays(key: jax.Array, n: int) -> jax.Array:
    """Random directions of random lengths, a few exactly vertical or horizontal, (n, 3)."""
    k_dir, k_len = jax.random.split(key)
    d = jax.random.normal(k_dir, (n, 3))
    d = d.at[:8].set(jnp.asarray([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0]] * 2, d.dtype))
    return d * jax.random.uniform(k_len, (n, 1), minval=0.2, maxval=3.0)


@pytest.mark.parametrize("generator", ["lab", "lab_clutter", "forest"])
def test_a_fan_equals_the_one_ray_functions(generator: str) -> None:
    keys = jax.random.split(jax.random.key(7), 3)
    layout = layouts.generator(generator)(keys[0])
    scene = layout.scene
    # Origins in the room's volume, some inside primitives.
    half = jnp.asarray(layout.bounds_half, jnp.float32)
    centre = layout.takeoff[:3]
    for i, key in enumerate(jax.random.split(keys[1], 4)):
        origin = centre + jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0) * half
        origin = origin.at[2].set(jnp.clip(origin[2], 0.05, 2.5))
        dirs = _rays(jax.random.fold_in(keys[2], i), RAYS)

        want = np.asarray(jax.vmap(geometry.ray_hits, PER_RAY)(scene, origin, dirs)).T
        got = np.asarray(jax.jit(ray_fan.fan_hits)(scene, origin, dirs.T))
        assert got.shape == want.shape
        grazing = np.isfinite(got) != np.isfinite(want)
        assert grazing.mean() <= GRAZING_SHARE, grazing.sum()
        finite = np.isfinite(want) & np.isfinite(got)
        np.testing.assert_allclose(got[finite], want[finite], rtol=HIT_RTOL, atol=1e-6)

        t_w, which_w, inst_w = jax.vmap(geometry.raycast_instance, PER_RAY)(scene, origin, dirs)
        t_g, which_g, inst_g = jax.jit(ray_fan.fan_first_hits)(scene, origin, dirs.T)
        ordered = np.sort(want, axis=0)
        near_tie = np.isfinite(ordered[0]) & (ordered[1] <= ordered[0] * (1 + TIE_RTOL))
        clear = ~near_tie & ~grazing.any(axis=0)
        assert clear.mean() > 0.95  # the rules leave out only a few rays
        np.testing.assert_array_equal(np.isfinite(t_g)[clear], np.isfinite(t_w)[clear])
        hit = clear & np.isfinite(np.asarray(t_w))
        np.testing.assert_allclose(np.asarray(t_g)[hit], np.asarray(t_w)[hit], rtol=HIT_RTOL)
        np.testing.assert_array_equal(np.asarray(which_g)[clear], np.asarray(which_w)[clear])
        np.testing.assert_array_equal(np.asarray(inst_g)[clear], np.asarray(inst_w)[clear])
        nearest = jax.vmap(geometry.raycast, PER_RAY)(scene, origin, dirs)
        np.testing.assert_allclose(
            np.asarray(ray_fan.fan_nearest(scene, origin, dirs.T))[clear],
            np.asarray(nearest)[clear], rtol=HIT_RTOL, atol=1e-6,
        )  # fmt: skip
        assert np.isfinite(want).any() and (~np.isfinite(want)).any()  # hits and misses both


def test_a_masked_primitive_is_never_hit() -> None:
    layout = layouts.generator("lab")(jax.random.key(1))
    scene = layout.scene.replace(box_mask=jnp.zeros_like(layout.scene.box_mask))
    origin = layout.takeoff[:3] + jnp.asarray([0.0, 0.0, 1.2])
    dirs = _rays(jax.random.key(2), 512)
    hits = np.asarray(ray_fan.fan_hits(scene, origin, dirs.T))
    c = scene.cylinders.shape[0]
    boxes = hits[c : c + scene.boxes.shape[0]]
    assert np.all(np.isinf(boxes))
