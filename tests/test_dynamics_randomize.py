"""Airframe sampling (RAPTOR's distribution), presets and crash predicates."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.dynamics import (
    RAPTOR_RANGES,
    RandomizationRanges,
    crazyflie,
    hover_state,
    sample_airframes,
    sample_disturbance,
    validate_airframe,
)
from jaxfly.dynamics.presets import PRESETS, preset_summary
from jaxfly.dynamics.randomize import _sample_batch
from jaxfly.dynamics.termination import CrashLimits, crashed, is_nan, tilt_angle

N = 2048


@pytest.fixture(scope="module")
def airframes():
    return sample_airframes(jax.random.key(0), N)


def test_samples_are_valid_and_batched(airframes):
    validate_airframe(airframes)
    assert airframes.batch_shape == (N,)
    assert airframes.rotor_positions.shape == (N, 4, 3)


def test_sampled_quantities_hit_their_ranges(airframes):
    """The derived ratios equal the sampled ones, so they must lie in RAPTOR's ranges."""
    r = RAPTOR_RANGES
    tw = np.asarray(airframes.thrust_to_weight())
    tti = np.asarray(airframes.torque_to_inertia())
    mass = np.asarray(airframes.mass)
    rel = 1e-4  # float32 arithmetic of the rescaling chain
    assert tw.min() >= r.thrust_to_weight[0] * (1 - rel) and tw.max() <= r.thrust_to_weight[1] * (
        1 + rel
    )
    assert tti.min() >= r.torque_to_inertia[0] * (1 - rel) and tti.max() <= r.torque_to_inertia[
        1
    ] * (1 + rel)
    assert mass.min() >= r.mass[0] and mass.max() <= r.mass[1]
    for field, bounds in (
        ("torque_constant", r.torque_constant),
        ("motor_tau_rise", r.motor_tau_rise),
        ("motor_tau_fall", r.motor_tau_fall),
    ):
        values = np.asarray(getattr(airframes, field))
        assert values.min() >= bounds[0] and values.max() <= bounds[1]
        np.testing.assert_array_equal(
            values, np.broadcast_to(values[:, :1], values.shape)
        )  # all rotors


def test_mass_is_uniform_in_linear_size(airframes):
    size = np.cbrt(np.asarray(airframes.mass))
    lo, hi = np.cbrt(RAPTOR_RANGES.mass[0]), np.cbrt(RAPTOR_RANGES.mass[1])
    # Kolmogorov-Smirnov distance to U(lo, hi); 1.63/sqrt(N) is the 1 % critical value.
    ordered = np.sort((size - lo) / (hi - lo))
    ks = np.max(np.abs(ordered - (np.arange(1, N + 1) / N)))
    assert ks < 1.63 / np.sqrt(N)


def test_arm_scales_with_mass(airframes):
    arm = np.abs(np.asarray(airframes.rotor_positions[:, 0, 0]))
    mass = np.asarray(airframes.mass)
    ratio = arm / (0.028 * np.cbrt(mass / float(crazyflie().mass)))
    # The size-deviation factor: N(-0.1, 0.1) mapped reciprocally for negatives -> mostly < 1.
    assert 0.6 < ratio.min() and ratio.max() < 1.4
    assert np.median(ratio) < 1.0


def test_sampling_is_reproducible_and_key_dependent():
    a = sample_airframes(jax.random.key(1), 8)
    b = sample_airframes(jax.random.key(1), 8)
    c = sample_airframes(jax.random.key(2), 8)
    np.testing.assert_array_equal(a.mass, b.mass)
    assert not np.allclose(a.mass, c.mass)


def test_sampling_does_not_recompile():

    sample_airframes(jax.random.key(0), 16)
    before = _sample_batch._cache_size()
    sample_airframes(jax.random.key(1), 16)
    assert _sample_batch._cache_size() == before


def test_disturbance_draw_scales_with_std(airframes):
    forces = jax.vmap(sample_disturbance)(jax.random.split(jax.random.key(3), N), airframes)
    std = np.asarray(airframes.disturbance_force_std)
    assert np.all(np.abs(np.asarray(forces)) <= 6 * std[:, None] + 1e-12)
    assert std.max() > 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mass": (1.0, 0.5)}, "mass must satisfy 0 < min <= max"),
        ({"thrust_to_weight": (0.8, 2.0)}, "must be > 1 to hover"),
        ({"mass_size_deviation": -0.1}, "must be >= 0"),
    ],
)
def test_bad_ranges(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RandomizationRanges(**kwargs)


def test_bad_sample_count():
    with pytest.raises(ValueError, match="n >= 1"):
        sample_airframes(jax.random.key(0), 0)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_presets_are_physical(name):
    summary = preset_summary(PRESETS[name]())
    assert 1.2 < summary["thrust_to_weight"] < 5.0  # the Crazyflie has 1.47
    assert 0.0 < summary["hover_command"] < 1.0


def test_preset_masses():
    assert abs(preset_summary(PRESETS["crazyflie"]())["mass_kg"] - 0.0306) < 1e-9
    assert abs(preset_summary(PRESETS["micro"]())["mass_kg"] - 0.25) < 1e-9
    assert abs(preset_summary(PRESETS["x500"]())["mass_kg"] - 2.0) < 1e-9


def test_crash_predicates():
    state = hover_state(crazyflie(), jnp.array([0.0, 0.0, 1.0]))
    limits = CrashLimits(
        floor_z=0.0, max_tilt=1.0, max_speed=5.0, bounds_half_extent=(2.0, 2.0, 2.0)
    )
    assert not crashed(state, limits)
    assert crashed(state.replace(position=jnp.array([0.0, 0.0, -0.1])), limits)
    assert crashed(state.replace(velocity=jnp.array([6.0, 0.0, 0.0])), limits)
    assert crashed(state.replace(position=jnp.array([2.5, 0.0, 1.0])), limits)
    assert crashed(state.replace(angular_velocity=jnp.array([40.0, 0.0, 0.0])), limits)
    flipped = state.replace(quaternion=jnp.array([0.0, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(tilt_angle(flipped), np.pi, atol=1e-6)
    assert crashed(flipped, limits)
    nan_state = state.replace(velocity=jnp.array([jnp.nan, 0.0, 0.0]))
    assert is_nan(nan_state) and crashed(nan_state, CrashLimits(max_angular_speed=None))
    # With every check disabled only NaN counts.
    assert not crashed(
        state.replace(position=jnp.array([0.0, 0.0, -100.0])), CrashLimits(max_angular_speed=None)
    )


def test_crash_predicate_vmaps():
    states = jax.vmap(hover_state)(sample_airframes(jax.random.key(4), 4))
    states = states.replace(position=states.position.at[2, 2].set(-1.0))
    out = jax.jit(jax.vmap(lambda s: crashed(s, CrashLimits(floor_z=0.0 - 0.5))))(states)
    np.testing.assert_array_equal(out, [False, False, True, False])
