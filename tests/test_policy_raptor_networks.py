"""RAPTOR's other network evaluations (fused gate products, scalars) on the official vectors."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.policy import raptor
from tests.policy_fixtures import raptor_params, shared_raptor_dir

TOLERANCE = 1e-5  # as tests/test_policy_raptor.py: float32 over 500-step recurrences

STEPS = {
    "fused": lambda params, h, x: raptor._network_fused(params, h, x),
    "unrolled": raptor.policy_step_unrolled,
}


@pytest.mark.parametrize("network", ["fused"])  # "unrolled": below, one step (slow to compile)
def test_network_meets_the_official_test_vectors(network: str) -> None:
    data = np.load(shared_raptor_dir() / "raptor_weights_and_test_vectors.npz")
    params = raptor_params()
    h0 = raptor.initial_hidden(params)
    step = STEPS[network]

    def one_sequence(xs: jax.Array) -> jax.Array:
        return jax.lax.scan(lambda h, x: step(params, h, x), h0, xs)[1]

    run = jax.jit(jax.vmap(one_sequence, in_axes=1, out_axes=1))
    output = np.asarray(run(jnp.asarray(data["example_input"])))
    assert np.max(np.abs(output - data["example_output"])) <= TOLERANCE


def test_every_network_is_the_same_function() -> None:
    params = raptor_params()
    keys = jax.random.split(jax.random.key(7), 2)
    hidden = 0.5 * jax.random.normal(keys[0], (8, 16))
    obs = jax.random.normal(keys[1], (8, 22))
    reference = jax.vmap(lambda h, x: raptor.policy_step(params, h, x))(hidden, obs)
    for network, step in STEPS.items():
        got = jax.jit(jax.vmap(lambda h, x, s=step: s(params, h, x)))(hidden, obs)
        for a, b in zip(got, reference, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-6, err_msg=network)
    with pytest.raises(ValueError, match="network must be one of"):
        dataclasses.replace(raptor.PX4_CONFIG, network="sparse")
