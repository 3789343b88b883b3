"""Faults injected into batched VLN episodes: the stack fails closed, the vehicle's failsafes act.

One batch of ten 12 s lab episodes on seed 0 (one program, compiled once; with the perfect
oracle the vehicle sets off for the trash bin at about 6 s and reaches it at about 9 s): no
fault, then one of each kind, the VLM and depth faults over the whole episode, the odometry and
link faults from 7 s on (in flight), and a second odometry jump of another size. The same
program runs the campaign of ``jaxfly bench faults --campaigns closed_loop``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfly.bench import faults_closed_loop
from jaxfly.dynamics import QuadState, get_preset, hover_state
from jaxfly.grounding.oracle import OracleParams
from jaxfly.sim import vln, vln_failsafe, vln_faults
from jaxfly.sim.vln_failsafe import Outcome
from jaxfly.sim.vln_faults import Detected, FaultKind, VehicleMode
from jaxfly.sim.vln_stages import planner_event
from jaxfly.stack import supervisor_jax
from jaxfly.stack.supervisor_codes import EventKind, Stage
from jaxfly.stack.supervisor_events import SupervisorConfig
from jaxfly.world import geometry
from jaxfly.world.scene import make_scene

PERFECT = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
DURATION_S = 12.0
CFG = vln.VlnConfig(duration_s=DURATION_S, faults=vln_faults.FaultConfig())
KINDS = [*FaultKind, FaultKind.ODOMETRY_JUMP]
IN_FLIGHT_S = 7.0  # on the way to the bin
CRAZYFLIE = get_preset("crazyflie")


def _faults() -> vln_faults.Faults:
    n = len(KINDS)
    flight = [
        k in (FaultKind.ODOMETRY_LOSS, FaultKind.ODOMETRY_JUMP, FaultKind.LINK_LOSS) for k in KINDS
    ]
    start = [IN_FLIGHT_S if f else 0.0 for f in flight]
    start[0] = np.inf
    return vln_faults.Faults(
        kind=jnp.asarray([int(k) for k in KINDS], jnp.int32),
        start_s=jnp.asarray(start, jnp.float32),
        end_s=jnp.full(n, jnp.inf, jnp.float32),
        offset=jnp.zeros((n, 3), jnp.float32)
        .at[KINDS.index(FaultKind.ODOMETRY_JUMP)]
        .set(jnp.asarray([0.8, 0.0, 0.0]))
        .at[-1]
        .set(jnp.asarray([1.5, 0.0, 0.0])),
        extra_latency_s=jnp.full(n, 4.0, jnp.float32),  # 4.8 s old: past the 3 s limit
    )


@pytest.fixture(scope="module")
def faulted() -> dict:
    episodes = vln.make_episodes([0] * len(KINDS), faults=_faults())
    return vln.run_vln(CFG, episodes, PERFECT)


def _row(out: dict, kind: FaultKind) -> dict:
    i = KINDS.index(kind)  # the first lane of that kind
    return {k: np.asarray(v)[i] for k, v in out.items() if np.ndim(v) >= 1 and len(v) == len(KINDS)}


def test_no_fault_flies_as_the_program_without_fault_code(faulted):
    plain = vln.run_vln(
        vln.VlnConfig(duration_s=DURATION_S), vln.make_episodes([0] * len(KINDS)), PERFECT
    )
    row = _row(faulted, FaultKind.NONE)
    assert row["success"] and row["outcome"] == Outcome.SUCCESS
    for name in ("success", "goals_published", "failure", "plans", "collision", "queries"):
        assert row[name] == plain[name][0], name
    np.testing.assert_allclose(row["goal_error_m"], plain["goal_error_m"][0], atol=1e-4)
    np.testing.assert_allclose(row["final_position"], plain["final_position"][0], atol=1e-4)


def test_no_fault_commits_an_unsafe_goal_or_collides(faulted):
    assert not np.any(faulted["unsafe_commits"]) and not np.any(faulted["collision"])
    assert not np.any(faulted["collision_after_commit"])


@pytest.mark.parametrize(
    "kind",
    [FaultKind.VLM_GARBAGE, FaultKind.VLM_TIMEOUT, FaultKind.VLM_LATENCY, FaultKind.DEPTH_DROPOUT],
)
def test_a_perception_fault_for_the_whole_flight_ends_as_a_safe_no_commit(faulted, kind):
    row = _row(faulted, kind)
    assert row["outcome"] == Outcome.NO_COMMIT and row["goals_published"] == 0
    assert row["plans"] == 0 and row["queries"] >= 1
    assert np.linalg.norm(row["final_position"][:2]) < 0.1  # it hovered at take-off


def test_nan_and_infinite_depth_is_read_as_invalid(faulted):
    row = _row(faulted, FaultKind.DEPTH_NAN)
    assert row["unsafe_commits"] == 0 and not row["collision"]
    assert row["goals_published"] >= 1  # 70 % of the pixels still read


def test_odometry_loss_in_flight_aborts_the_mission_and_the_vehicle_lands(faulted):
    row = _row(faulted, FaultKind.ODOMETRY_LOSS)
    assert row["detected"] == Detected.ODOMETRY_STALE and row["vehicle_mode"] == VehicleMode.LANDED
    assert row["outcome"] == Outcome.LAND and not row["collision"]
    assert row["final_position"][2] < 0.3 and row["flight_time_s"] < DURATION_S
    assert not row["landed_on_object"]  # on the way to the bin: it came down on the floor


def _landing(quad: QuadState, support_z: float) -> tuple:
    """One tick of the vehicle's side in LAND mode since t = 0, at t = 0.5 s."""
    cfg = vln_faults.FaultConfig()
    one = jax.tree.map(lambda x: x[0], vln_faults.no_faults(1))
    fs = vln_faults.init_state(quad).replace(
        vehicle_mode=jnp.asarray(VehicleMode.LAND, jnp.int32), vehicle_at=quad.position
    )
    hover = vln_failsafe.hold_setpoint(quad.position, jnp.zeros(()))
    t, floor = jnp.asarray(0.5), jnp.asarray(0.0)
    return vln_failsafe.vehicle_target(
        cfg, one, fs, t, hover, quad, quad, floor, jnp.asarray(support_z)
    )


def test_a_landing_over_an_object_touches_down_on_its_top():
    # A bin's rim: a landing body whose disc overlaps it rests on the rim, not beside the bin.
    scene = make_scene([[2.54, 0.12, 0.2, 0.0, 0.56]])
    over_rim = jnp.asarray([2.54 - 0.28, 0.12, 0.0])
    support = float(geometry.support_height(scene, over_rim.at[2].set(1.0), 0.1))
    assert support == pytest.approx(0.56)
    high = hover_state(CRAZYFLIE, over_rim.at[2].set(1.0))
    fs, target, _ = _landing(high, support)
    assert fs.vehicle_mode == VehicleMode.LAND and not fs.landed_on_object
    assert float(target.position[2]) == pytest.approx(1.0 - 0.7 * 0.5)  # MPC_LAND_SPEED
    low = hover_state(CRAZYFLIE, over_rim.at[2].set(support + 0.14))
    fs, target, _ = _landing(low, support)
    assert fs.vehicle_mode == VehicleMode.LANDED and bool(fs.landed_on_object)
    assert not bool(geometry.collides(scene, low.position, 0.1))  # it rests above the rim
    np.testing.assert_allclose(target.position, low.position)
    # The floor: landed, not on an object.
    fs, _, _ = _landing(hover_state(CRAZYFLIE, jnp.asarray([0.0, 0.0, 0.14])), 0.0)
    assert fs.vehicle_mode == VehicleMode.LANDED and not bool(fs.landed_on_object)


def test_an_odometry_jump_in_flight_aborts_and_holds(faulted):
    row = _row(faulted, FaultKind.ODOMETRY_JUMP)
    assert row["detected"] == Detected.ODOMETRY_JUMP and row["outcome"] == Outcome.HOLD
    assert row["goals_published"] == 1 and not row["collision"]
    # Held on the way, where it was: a shift of the estimate by 0.8 m or by 1.5 m along x leaves
    # the vehicle at the same place (it is not flown towards the shifted estimate).
    bigger = {k: np.asarray(v)[-1] for k, v in faulted.items() if np.ndim(v) >= 1}
    none = _row(faulted, FaultKind.NONE)
    assert bigger["detected"] == Detected.ODOMETRY_JUMP
    np.testing.assert_allclose(bigger["final_position"], row["final_position"], atol=0.01)
    assert 0.3 < row["final_position"][0] < none["final_position"][0] - 0.3


def test_link_loss_in_flight_ends_in_the_vehicles_hold(faulted):
    row = _row(faulted, FaultKind.LINK_LOSS)
    assert row["vehicle_mode"] == VehicleMode.HOLD and row["outcome"] == Outcome.HOLD
    assert row["detected"] == Detected.NONE and not row["collision"]
    # Held from 6 + 1 s (COM_OF_LOSS_T) for 2 s (settle_s): the episode ended there.
    assert row["flight_time_s"] == pytest.approx(IN_FLIGHT_S + 1.0 + 2.0, abs=0.25)


def test_the_campaign_counts_every_episode_by_fault_and_outcome(faulted):
    kinds = ("none", *vln_faults.FAULTS, "odometry_jump")  # the fixture's shape: one program
    got = faults_closed_loop.campaign(len(kinds), 0, len(kinds), DURATION_S, kinds)
    assert got["inputs"] == len(kinds) and got["compile_s"] == 0.0  # the fixture's program
    assert sum(sum(v.values()) for v in got["by_fault"].values()) == len(kinds)
    assert got["unsafe_commits"] == 0 and got["findings"] == got["collisions"] == 0
    assert set(got["by_fault"]) == set(kinds)
    assert sum(got["by_fault"]["odometry_jump"].values()) == 2


def test_garbage_answers_never_publish_and_never_pass_the_commit_check():
    params = supervisor_jax.make_params(SupervisorConfig())
    origin = jnp.asarray([0.0, 0.0, 1.2])  # the take-off pose at flight altitude
    good = planner_event(0, 1.0).replace(
        kind=jnp.asarray(EventKind.PREDICTION, jnp.int32),
        cell=jnp.asarray(4, jnp.int32),
        confidence=jnp.asarray(0.9),
        goal=jnp.asarray([1.0, 0.0, 1.2]),
        depth_m=jnp.asarray(1.0),
        stage=jnp.asarray(Stage.OK, jnp.int32),
        valid=jnp.asarray(True),
    )
    always = vln_faults.Faults(
        kind=jnp.asarray(FaultKind.VLM_GARBAGE, jnp.int32),
        start_s=jnp.asarray(0.0),
        end_s=jnp.asarray(jnp.inf),
        offset=jnp.zeros(3),
        extra_latency_s=jnp.asarray(0.0),
    )
    keys = jax.random.split(jax.random.key(3), 2000)
    garbage = jax.vmap(lambda k: vln_faults.corrupt_answer(always, jnp.asarray(1.0), k, good))(keys)
    # A supervisor one prediction short of consensus on the same cell.
    carry = supervisor_jax.init_carry(origin)
    for t in (0.0, 0.5):
        carry, _ = supervisor_jax.step(params, carry, good.replace(t=jnp.asarray(t)))
    fs = vln_faults.init_state(_hover())
    _, decision = jax.vmap(lambda e: supervisor_jax.step(params, carry, e))(garbage)
    ok = jax.vmap(lambda e: vln_faults.commit_ok(params, origin, e, e.goal, fs))(garbage)
    assert not np.any(decision.publish) and not np.any(ok)
    _, clean = supervisor_jax.step(params, carry, good)
    assert bool(clean.publish) and bool(vln_faults.commit_ok(params, origin, good, good.goal, fs))


def _hover() -> QuadState:
    return hover_state(get_preset("crazyflie"), jnp.asarray([0.0, 0.0, 1.2]))


def test_the_odometry_check_passes_fast_flight_and_catches_a_jump_and_a_stall():
    cfg = vln_faults.FaultConfig()
    quad = _hover().replace(velocity=jnp.asarray([3.0, 0.0, 0.0]))
    jump = vln_faults.Faults(
        kind=jnp.asarray(FaultKind.ODOMETRY_JUMP, jnp.int32),
        start_s=jnp.asarray(0.5),
        end_s=jnp.asarray(jnp.inf),
        offset=jnp.asarray([0.3, 0.0, 0.0]),
        extra_latency_s=jnp.asarray(0.0),
    )
    fs = vln_faults.init_state(quad)
    for i in range(1, 60):  # 3 m/s: 3 cm a tick, no jump before 0.5 s
        t = jnp.asarray(i * 0.01)
        moved = quad.replace(position=quad.position + quad.velocity * t)
        fs, _, _ = vln_faults.odometry(cfg, jump, fs, t, moved)
        assert int(fs.detected) == (Detected.ODOMETRY_JUMP if i >= 50 else Detected.NONE), i
    lost = jump.replace(kind=jnp.asarray(FaultKind.ODOMETRY_LOSS, jnp.int32))
    fs = vln_faults.init_state(quad)
    for i in range(1, 120):
        fs, stack, _ = vln_faults.odometry(cfg, lost, fs, jnp.asarray(i * 0.01), quad)
    assert int(fs.detected) == Detected.ODOMETRY_STALE
    np.testing.assert_allclose(stack.position, quad.position)  # the last sample, frozen


def test_depth_faults_blank_or_poison_the_frame():
    cfg = vln_faults.FaultConfig()
    depth = jnp.full((120, 160), 2.0)
    f = vln_faults.Faults(
        kind=jnp.asarray(FaultKind.DEPTH_NAN, jnp.int32),
        start_s=jnp.asarray(1.0),
        end_s=jnp.asarray(2.0),
        offset=jnp.zeros(3),
        extra_latency_s=jnp.asarray(0.0),
    )
    key = jax.random.key(0)
    assert np.array_equal(vln_faults.corrupt_depth(cfg, f, jnp.asarray(0.5), key, depth), depth)
    bad = ~np.isfinite(np.asarray(vln_faults.corrupt_depth(cfg, f, jnp.asarray(1.5), key, depth)))
    assert bad.mean() == pytest.approx(cfg.nan_share, abs=0.02)
    dropout = f.replace(kind=jnp.asarray(FaultKind.DEPTH_DROPOUT, jnp.int32))
    assert not np.any(vln_faults.corrupt_depth(cfg, dropout, jnp.asarray(1.5), key, depth))


def test_faults_are_sampled_in_turn_within_the_episode():
    got = vln_faults.sample_faults(jax.random.key(1), 32, duration_s=30.0)
    kinds = np.asarray(got.kind)
    assert kinds.tolist() == [int(FaultKind[k.upper()]) for k in vln_faults.FAULTS] * 4
    start, end = np.asarray(got.start_s), np.asarray(got.end_s)
    assert np.all((start >= 1.0) & (start <= 18.0)) and np.all(end > start)
    odometry = np.isin(kinds, [FaultKind.ODOMETRY_LOSS, FaultKind.ODOMETRY_JUMP])
    assert np.all(np.isinf(end[odometry])) and np.all(np.isfinite(end[~odometry]))


def test_bad_fault_settings_raise_value_error():
    with pytest.raises(ValueError, match="choose from none, vlm_garbage"):
        vln_faults.sample_faults(jax.random.key(0), 4, ("gremlins",))
    with pytest.raises(ValueError, match="nan_share"):
        vln_faults.FaultConfig(nan_share=2.0)
    with pytest.raises(ValueError, match="faults must be a FaultConfig"):
        vln.VlnConfig(faults=True)
    with pytest.raises(ValueError, match="2 seeds need 2 faults"):
        vln.make_episodes([0, 1], faults=vln_faults.no_faults(3))
    with pytest.raises(ValueError, match="give the episodes faults"):
        vln.run_vln(CFG, vln.make_episodes([0]))
