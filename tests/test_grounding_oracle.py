"""The oracle's noise model: Table IV's rates, neighbour confusion and confidences, as parameters.

Rates are checked on 10^5 vmapped queries against the parameters within 5 binomial standard
deviations (a false alarm in about 1 of 1.7 million runs); neighbours against hand-listed cells;
confidences against scipy's Beta distribution; the supervisor's threshold against the share the
oracle's documentation states.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxfly.grounding.backends import OracleConfig
from jaxfly.grounding.grid import GRID_MODES
from jaxfly.grounding.oracle import OracleParams, oracle_query, oracle_sample, true_cell
from jaxfly.stack import supervisor_jax
from jaxfly.stack.supervisor_codes import EventKind, Reason, Stage

N = 100_000
KEYS = jax.random.split(jax.random.PRNGKey(0), N)
# Hand-listed neighbours (cells sharing an edge or a corner), row-major from the top-left.
NEIGHBOURS_3X3 = {0: {1, 3, 4}, 4: {0, 1, 2, 3, 5, 6, 7, 8}}
NEIGHBOURS_5X5 = {6: {0, 1, 2, 5, 7, 10, 11, 12}, 24: {18, 19, 23}}


@functools.cache
def _sampler(n_cells: int):  # noqa: ANN202 - one compiled vmapped sampler per grid size
    return jax.jit(
        jax.vmap(
            lambda p, k, c, present: oracle_sample(p, k, c, present, n_cells),
            in_axes=(None, 0, None, None),
        )
    )


def _draw(params: OracleParams, cell: int, present: bool, n_cells: int = 9) -> tuple:
    params = jax.tree.map(jnp.asarray, params)  # arrays: new values do not recompile
    out = _sampler(n_cells)(params, KEYS, jnp.int32(cell), jnp.asarray(present))
    return tuple(np.asarray(x) for x in out)


def _close(count: int, n: int, p: float) -> bool:
    return abs(count / n - p) <= 5.0 * np.sqrt(p * (1.0 - p) / n)


def test_a_present_referent_follows_table_iv_and_the_neighbour_share() -> None:
    p = OracleParams()
    cells, _, malformed = _draw(p, 0, True)  # the top-left corner: 3 neighbours, 5 other cells
    committed = cells[cells >= 0]
    wrong = committed[committed != 0]
    assert _close(np.sum(cells < 0), N, 0.485) and not malformed.any()
    assert _close(np.sum(committed == 0), committed.size, 0.88)
    on_neighbour = np.isin(wrong, list(NEIGHBOURS_3X3[0]))
    assert _close(on_neighbour.sum(), wrong.size, 0.8)
    for c in range(1, 9):  # uniform within each group
        share = 0.8 / 3 if c in NEIGHBOURS_3X3[0] else 0.2 / 5
        assert _close(np.sum(wrong == c), wrong.size, share), c


def test_an_absent_referent_is_hallucinated_onto_the_centre() -> None:
    cells, _, _ = _draw(OracleParams(), 0, False)
    committed = cells[cells >= 0]
    assert _close(np.sum(cells < 0), N, 0.66)
    assert _close(np.sum(committed == 4), committed.size, 0.79)
    wrong = committed[committed != 4]  # every other cell neighbours the centre: uniform on 8
    assert all(_close(np.sum(wrong == c), wrong.size, 1 / 8) for c in NEIGHBOURS_3X3[4])


@pytest.mark.parametrize("cell", sorted(NEIGHBOURS_5X5))
def test_wrong_commitments_land_on_neighbours_only(cell: int) -> None:
    p = OracleParams(p_not_visible_present=0.0, p_modal_region=0.5, p_neighbour=1.0)
    cells, _, _ = _draw(p, cell, True, n_cells=25)
    wrong = cells[cells != cell]
    assert _close(wrong.size, N, 0.5)
    assert set(np.unique(wrong)) == NEIGHBOURS_5X5[cell]
    for c in NEIGHBOURS_5X5[cell]:
        assert _close(np.sum(wrong == c), wrong.size, 1 / len(NEIGHBOURS_5X5[cell])), c
    never = OracleParams(p_not_visible_present=0.0, p_modal_region=0.5, p_neighbour=0.0)
    cells, _, _ = _draw(never, cell, True, n_cells=25)
    assert not np.isin(cells[cells != cell], list(NEIGHBOURS_5X5[cell])).any()


def test_every_rate_is_a_parameter() -> None:
    p = OracleParams(
        p_not_visible_present=0.0,
        p_modal_region=1.0,
        p_malformed=0.25,
        hallucination_cell=2,
        p_not_visible_absent=0.0,
        p_hallucination_modal=1.0,
    )
    cells, _, malformed = _draw(p, 7, True)
    assert np.all(cells == 7) and _close(malformed.sum(), N, 0.25)
    cells, _, _ = _draw(p, 7, False)
    assert np.all(cells == 2)
    cells, _, _ = _draw(OracleParams(p_not_visible_present=0.0), 0, True, n_cells=1)
    assert np.all(cells == 0)  # one cell: nothing to confuse it with


def test_confidences_are_the_documented_beta_distributions() -> None:
    cells, conf, _ = _draw(OracleParams(), 0, True)
    right, wrong = conf[cells == 0], conf[(cells >= 0) & (cells != 0)]
    assert 0.0 <= conf.min() and conf.max() <= 1.0
    for sample, (a, b) in ((right, (8.0, 2.0)), (wrong, (5.0, 5.0))):
        for x in (0.3, 0.5, 0.7, 0.9):
            assert _close(np.sum(sample < x), sample.size, stats.beta.cdf(x, a, b)), (a, b, x)
    # The shares below the supervisor's default threshold that the oracle's docstring states.
    assert stats.beta.cdf(0.5, 8, 2) == pytest.approx(10 / 512) and stats.beta.cdf(0.5, 5, 5) == 0.5


def test_the_supervisor_threshold_rejects_the_documented_share() -> None:
    # Each commitment as the first prediction of a fresh supervisor: it qualifies (consensus
    # starts) unless its confidence is below the threshold; goal and depth are valid and in bounds.
    cells, conf, _ = _draw(OracleParams(), 0, True)
    cells, conf = cells[cells >= 0], conf[cells >= 0]
    n = cells.size
    events = supervisor_jax.SupervisorEvent(
        kind=jnp.full(n, EventKind.PREDICTION, jnp.int32),
        t=jnp.ones(n),
        cell=jnp.asarray(cells, jnp.int32),
        confidence=jnp.asarray(conf),
        goal=jnp.tile(jnp.array([1.0, 0.0, 1.0]), (n, 1)),
        depth_m=jnp.full(n, 1.0),
        stage=jnp.full(n, Stage.OK, jnp.int32),
        valid=jnp.ones(n, bool),
        status=jnp.zeros(n, jnp.int32),
    )
    params = supervisor_jax.make_params()  # confidence_threshold 0.5
    carry = supervisor_jax.init_carry(jnp.array([0.0, 0.0, 1.0]))
    step = jax.jit(jax.vmap(supervisor_jax.step, in_axes=(None, None, 0)))
    _, decision = step(params, carry, events)
    reason = np.asarray(decision.reason)
    assert set(np.unique(reason)) == {Reason.LOW_CONFIDENCE, Reason.CONSENSUS_STARTED}
    assert _close(np.sum(reason == Reason.LOW_CONFIDENCE), n, 0.88 * 10 / 512 + 0.12 * 0.5)


def test_oracle_query_reads_the_mask_and_vmaps_as_a_loop() -> None:
    grid = GRID_MODES["3x3"]
    masks = np.zeros((3, 24, 32), bool)
    masks[0, 1:7, 2:9] = True  # top-left cell
    masks[1, 17:23, 12:20] = True  # bottom-centre cell
    masks[1, 0:2, 0:2] = True  # a few stray pixels elsewhere: the cell with most pixels wins
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    sure = OracleParams(p_not_visible_present=0.0, p_modal_region=1.0)
    query = functools.partial(oracle_query, grid=grid, min_pixels=20)
    batch = jax.jit(jax.vmap(query, in_axes=(None, 0, 0)))(sure, keys, jnp.asarray(masks))
    np.testing.assert_array_equal(batch.true_cell[:2], [0, 7])
    np.testing.assert_array_equal(batch.present, [True, True, False])  # mask 2 is empty
    np.testing.assert_array_equal(batch.cell[:2], [0, 7])
    for i in range(3):  # vmap equals a loop of single (eager) queries
        one = query(sure, keys[i], jnp.asarray(masks[i]))
        for got, want in zip(one, batch, strict=True):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want[i]), rtol=1e-6)
        assert int(true_cell(masks[i], grid)[0]) == int(one.true_cell)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("p_neighbour", 1.5),
        ("p_modal_region", -0.1),
        ("confidence_mean_right", 1.0),
        ("confidence_mean_wrong", 0.0),
        ("confidence_concentration", 0.0),
        ("hallucination_cell", -2),
    ],
)
def test_bad_settings_are_refused_by_name(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        OracleConfig(params=OracleParams(**{field: value}))
