"""RAPTOR in flax: official test vectors, checkpoint loading, observation, 100/400 Hz modes."""

from __future__ import annotations

import math
import shutil

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.dynamics import QuadState, crazyflie, quaternion_multiply, rotation_matrix
from jaxfly.dynamics.setpoint import Setpoint, hold
from jaxfly.policy import raptor
from jaxfly.policy.raptor_checkpoint import load_checkpoint
from tests.policy_fixtures import raptor_params, shared_raptor_dir

# float32 network, 500-step recurrences: the reference loader reaches 8.9e-7 in float64;
# 1e-5 is the required bound and leaves room for float32 accumulation order.
TOLERANCE = 1e-5


def _run_sequences(params: dict, inputs: np.ndarray) -> np.ndarray:
    """Sequence-first (T, B, 22) -> (T, B, 4) with the GRU reset to h0 at t = 0 (scan + vmap)."""
    h0 = raptor.initial_hidden(params)

    def one_sequence(xs: jax.Array) -> jax.Array:
        def body(h: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
            return raptor.policy_step(params, h, x)

        return jax.lax.scan(body, h0, xs)[1]

    return np.asarray(jax.jit(jax.vmap(one_sequence, in_axes=1, out_axes=1))(jnp.asarray(inputs)))


@pytest.mark.parametrize(
    "vectors", ["raptor_weights_and_test_vectors.npz", "raptor_test_vectors_px4blob.npz"]
)
def test_official_test_vectors(vectors: str) -> None:
    data = np.load(shared_raptor_dir() / vectors)
    output = _run_sequences(raptor_params(), data["example_input"])
    assert output.shape == data["example_output"].shape
    assert np.max(np.abs(output - data["example_output"])) <= TOLERANCE


def test_checkpoint_weights_match_the_independent_npz_extraction() -> None:
    ckpt = load_checkpoint(shared_raptor_dir() / "raptor_checkpoint.h5")
    npz = np.load(shared_raptor_dir() / "raptor_weights_and_test_vectors.npz")
    for field, key in [
        ("dense0_w", "dense0_W"),
        ("gru_w_ih", "gru_W_ih"),
        ("gru_w_hh", "gru_W_hh"),
        ("gru_b_ih", "gru_b_ih"),
        ("gru_b_hh", "gru_b_hh"),
        ("gru_h0", "gru_h0"),
        ("dense2_w", "dense2_W"),
        ("dense2_b", "dense2_b"),
        ("dense0_b", "dense0_b"),
    ]:
        np.testing.assert_array_equal(getattr(ckpt, field), npz[key])
    assert ckpt.meta["environment"]["name"] == "l2f"


def test_default_checkpoint_is_foundation_policys_and_equal() -> None:
    installed = load_checkpoint()
    shared = load_checkpoint(shared_raptor_dir() / "raptor_checkpoint.h5")
    assert installed.path.endswith("checkpoint.h5") and "foundation_policy" in installed.path
    np.testing.assert_array_equal(installed.gru_w_hh, shared.gru_w_hh)


def test_missing_checkpoint_says_what_to_do(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="--checkpoint"):
        raptor.load_params(tmp_path / "nope.h5")


def test_wrong_file_is_rejected(tmp_path) -> None:
    not_hdf5 = tmp_path / "x.h5"
    not_hdf5.write_text("hello")
    with pytest.raises(ValueError, match="not an HDF5 file"):
        raptor.load_params(not_hdf5)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_group("critic")
    with pytest.raises(ValueError, match="actor/layers"):
        raptor.load_params(other)


def _edit_layer(layer, how: str) -> None:  # noqa: ANN001
    if how == "type":
        layer.attrs["type"] = "gru"
    elif how == "activation":
        layer.attrs["activation_function"] = "TANH"
    elif how == "missing":
        del layer["weights"]
    else:  # a layer of another width
        del layer["weights"]["parameters"]
        layer["weights"].create_dataset("parameters", data=np.zeros((8, 22), np.float32))


@pytest.mark.parametrize(
    ("how", "message"),
    [
        ("type", "layer 0 must be 'dense', got 'gru'"),
        ("activation", "layer 0 must use activation RELU, got TANH"),
        ("missing", "has no 'weights'"),
        ("shape", r"must have shape \(16, 22\), got \(8, 22\)"),
    ],
)
def test_edited_checkpoints_name_what_is_wrong(tmp_path, how: str, message: str) -> None:
    edited = tmp_path / "edited.h5"
    shutil.copy(shared_raptor_dir() / "raptor_checkpoint.h5", edited)
    with h5py.File(edited, "r+") as f:
        _edit_layer(f["actor"]["layers"]["0"], how)
    with pytest.raises(ValueError, match=message):
        raptor.load_params(edited)


def _random_states(key: jax.Array, n: int) -> QuadState:
    ks = jax.random.split(key, 5)
    q = jax.random.normal(ks[1], (n, 4))
    return QuadState(
        position=jax.random.normal(ks[0], (n, 3)),
        quaternion=q / jnp.linalg.norm(q, axis=-1, keepdims=True),
        velocity=jax.random.normal(ks[2], (n, 3)),
        angular_velocity=jax.random.normal(ks[3], (n, 3)),
        rotor_state=jax.random.uniform(ks[4], (n, 4)),
        disturbance_force=jnp.zeros((n, 3)),
        disturbance_torque=jnp.zeros((n, 3)),
    )


def test_observation_layout_matches_l2f() -> None:
    state = jax.tree_util.tree_map(lambda x: x[0], _random_states(jax.random.key(0), 1))
    target = jnp.array([0.1, -0.2, 0.3])
    prev = jnp.array([0.1, 0.2, 0.3, 0.4])
    obs = raptor.observation(state, hold(target), prev, raptor.L2F_CONFIG)
    # l2f (40_observe.h): p - p_target, R row-major, v - v_target, omega, newest action.
    rot = np.asarray(rotation_matrix(state.quaternion)).ravel()
    expected = np.concatenate(
        [state.position - target, rot, state.velocity, state.angular_velocity, prev]
    )
    np.testing.assert_allclose(obs, expected, atol=1e-6)


def test_observation_clips_like_px4_in_the_target_yaw_frame() -> None:
    state = jax.tree_util.tree_map(lambda x: x[0], _random_states(jax.random.key(1), 1))
    state = state.replace(position=jnp.array([3.0, 0.0, -2.0]), velocity=jnp.array([0.0, 5.0, 0.1]))
    yaw = math.pi / 2
    sp = Setpoint(
        position=jnp.zeros(3),
        velocity=jnp.zeros(3),
        acceleration=jnp.zeros(3),
        yaw=jnp.asarray(yaw),
    )
    obs = raptor.observation(state, sp, jnp.zeros(4), raptor.PX4_CONFIG)
    # World +x is the target frame's -y when the target faces +y; clipped to 0.5 m and 1 m/s.
    np.testing.assert_allclose(obs[0:3], [0.0, -0.5, -0.5], atol=1e-6)
    np.testing.assert_allclose(obs[12:15], [1.0, 0.0, 0.1], atol=1e-6)


def test_observation_is_invariant_to_a_common_yaw_rotation() -> None:
    state = jax.tree_util.tree_map(lambda x: x[0], _random_states(jax.random.key(2), 1))
    psi = 0.7
    q_z = jnp.array([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)])
    rot_z = rotation_matrix(q_z)

    turned = state.replace(
        position=rot_z @ state.position,
        velocity=rot_z @ state.velocity,
        quaternion=quaternion_multiply(q_z, state.quaternion),
    )
    sp0 = hold(jnp.array([0.2, 0.1, 0.0]))
    sp1 = Setpoint(
        position=rot_z @ sp0.position,
        velocity=sp0.velocity,
        acceleration=sp0.acceleration,
        yaw=jnp.asarray(psi),
    )
    a = raptor.observation(state, sp0, jnp.zeros(4), raptor.L2F_CONFIG)
    b = raptor.observation(turned, sp1, jnp.zeros(4), raptor.L2F_CONFIG)
    np.testing.assert_allclose(a, b, atol=1e-5)


def test_jit_vmap_equal_eager_and_loop_without_recompiling() -> None:
    params = raptor_params()
    obs = jax.random.normal(jax.random.key(3), (5, 22))
    hidden = jax.random.normal(jax.random.key(4), (5, 16))
    eager = [raptor.policy_step(params, hidden[i], obs[i]) for i in range(5)]
    batched = jax.jit(jax.vmap(raptor.policy_step, in_axes=(None, 0, 0)))
    h_b, a_b = batched(params, hidden, obs)
    for i, (h_e, a_e) in enumerate(eager):
        np.testing.assert_allclose(h_b[i], h_e, atol=1e-6)
        np.testing.assert_allclose(a_b[i], a_e, atol=1e-6)
    batched(params, hidden + 1.0, obs * 2.0)
    assert batched._cache_size() == 1


def test_initial_carry_reproduces_l2f_action_history() -> None:
    airframe = crazyflie()
    state = jax.tree_util.tree_map(lambda x: x[0], _random_states(jax.random.key(5), 1))
    carry = raptor.init_carry(raptor.L2F_CONFIG, raptor_params(), airframe, state)
    np.testing.assert_allclose(carry.previous_action, 2 * state.rotor_state - 1, atol=1e-6)
    np.testing.assert_array_equal(carry.hidden, np.zeros(16))
    zero = raptor.init_carry(
        raptor.RaptorConfig(initial_previous_action=0.0), raptor_params(), airframe, state
    )
    np.testing.assert_array_equal(zero.previous_action, np.zeros(4))


def test_400hz_equals_100hz_on_committed_steps() -> None:
    params, airframe = raptor_params(), crazyflie()
    native_steps = 12
    states = _random_states(jax.random.key(6), 4 * native_steps)
    native = jax.tree_util.tree_map(lambda x: x[::4], states)  # the states at committed calls
    sp = hold(jnp.array([0.1, 0.0, -0.1]))
    cfg100 = raptor.PX4_CONFIG
    cfg400 = raptor.RaptorConfig(control_rate_hz=400)
    first = jax.tree_util.tree_map(lambda x: x[0], states)

    def run(cfg: raptor.RaptorConfig, seq: QuadState) -> tuple:
        def body(carry: raptor.RaptorCarry, s: QuadState) -> tuple:
            carry, action = raptor.control_step(cfg, params, carry, s, sp)
            return carry, (action, carry.hidden, carry.previous_action)

        return jax.lax.scan(body, raptor.init_carry(cfg, params, airframe, first), seq)[1]

    a100, h100, p100 = run(cfg100, native)
    a400, h400, p400 = run(cfg400, states)
    np.testing.assert_allclose(a400[::4], a100, atol=1e-6)
    np.testing.assert_allclose(h400[::4], h100, atol=1e-6)
    np.testing.assert_allclose(p400[::4], p100, atol=1e-6)
    # In between, the committed state does not move, yet the outputs follow the new observations.
    np.testing.assert_array_equal(h400[1::4], h400[::4])
    assert not np.allclose(a400[1::4], a400[::4])


def test_unsupported_rate_is_rejected() -> None:
    with pytest.raises(ValueError, match="multiple of 100"):
        raptor.RaptorConfig(control_rate_hz=250)
