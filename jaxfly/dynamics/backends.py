"""One registry of dynamics backends with a common interface.

Every backend offers, for one world, ``init(params, QuadState) -> state``,
``step(params, state, action) -> state`` and ``observe(state) -> QuadState``; ``make_params``
builds (possibly batched) parameters from airframes once, and ``in_axes(params)`` says how to
vmap them. :func:`vmap_step` and :func:`vmap_init` do the batching at the edge.

Batched values are exchanged batch-first. Hot loops may keep a backend's preferred layout
(``batch_axis``: -1 for the analytic backend, whose step is ~4x faster batch-last on the CPU; 0
for MJX) by converting once with :func:`to_layout` / :func:`from_layout` and stepping with
:func:`vmap_step_in_layout`.

* ``analytic``: :func:`jaxfly.dynamics.analytic.step`, the l2f model (fast path).
* ``mjx``: :mod:`jaxfly.dynamics.mjx_backend`, MuJoCo XLA with contacts for obstacle layouts.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
from flax import struct

from jaxfly.dynamics import analytic
from jaxfly.dynamics.airframe import Airframe
from jaxfly.dynamics.batching import to_batch_first, to_batch_last
from jaxfly.dynamics.geometry import EMPTY, Geometry
from jaxfly.dynamics.state import QuadState


@struct.dataclass
class AnalyticParams:
    """Parameters of the analytic backend: the airframe(s) and the static step length."""

    airframe: Airframe
    dt: float = struct.field(pytree_node=False, default=analytic.DEFAULT_DT)


class Backend(NamedTuple):
    """A dynamics backend (see the module docstring for the contract)."""

    name: str
    make_params: Callable[[Airframe, Geometry, float], Any]
    in_axes: Callable[[Any], Any]
    init: Callable[[Any, QuadState], Any]
    step: Callable[[Any, Any, jax.Array], Any]
    observe: Callable[[Any], QuadState]
    batch_axis: int = 0
    # Whether a program over the parameters depends on their shapes only. MJX's model keeps the
    # first airframe's values as static data, so its programs can only be compiled once the
    # airframes are known; the analytic parameters are arrays throughout.
    shape_only_params: bool = True


def _analytic_params(airframes: Airframe, layout: Geometry, dt: float) -> AnalyticParams:
    if layout.has_geometry:
        raise ValueError(
            "the analytic backend is contact-free; use --backend mjx for layouts with obstacles"
        )
    return AnalyticParams(airframe=airframes, dt=dt)


def _analytic_step(params: AnalyticParams, state: QuadState, action: jax.Array) -> QuadState:
    return analytic.step(params.airframe, state, action, params.dt)


ANALYTIC = Backend(
    name="analytic",
    make_params=_analytic_params,
    in_axes=lambda params: jax.tree_util.tree_map(lambda _: 0, params),
    init=lambda params, state: state,
    step=_analytic_step,
    observe=lambda state: state,
    batch_axis=-1,
)


def _mjx_backend() -> Backend:
    # Imported lazily: MuJoCo is only loaded when the MJX backend is asked for.
    from jaxfly.dynamics import mjx_backend

    return Backend(
        name="mjx",
        make_params=mjx_backend.make_params,
        in_axes=mjx_backend.params_in_axes,
        init=mjx_backend.init_state,
        step=mjx_backend.step,
        observe=mjx_backend.quad_state,
        shape_only_params=False,
    )


BACKENDS: dict[str, Callable[[], Backend]] = {
    "analytic": lambda: ANALYTIC,
    "mjx": _mjx_backend,
}


def get_backend(name: str) -> Backend:
    """Returns the named backend.

    Raises:
        ValueError: For an unknown name, listing the known ones.
    """
    if name not in BACKENDS:
        raise ValueError(f"unknown dynamics backend {name!r}; known: {', '.join(BACKENDS)}")
    return BACKENDS[name]()


def build(
    name: str, airframes: Airframe, layout: Geometry = EMPTY, dt: float = analytic.DEFAULT_DT
) -> tuple[Backend, Any]:
    """Resolves a backend by name and builds its parameters once.

    Args:
        name: A registry key (``analytic``, ``mjx``).
        airframes: One airframe or a batch (leading axis).
        layout: Obstacles (:mod:`jaxfly.dynamics.geometry`), shared or one per world (mjx only).
        dt: Step length [s].
    """
    backend = get_backend(name)
    return backend, backend.make_params(airframes, layout, dt)


def vmap_init(backend: Backend, params: Any, states: QuadState) -> Any:
    """Initialises a batch of worlds (params and states with a leading axis)."""
    return jax.vmap(backend.init, in_axes=(backend.in_axes(params), 0))(params, states)


def vmap_step(backend: Backend, params: Any) -> Callable[[Any, Any, jax.Array], Any]:
    """The batched step ``(params, states, actions) -> states``, everything batch-first."""
    return jax.vmap(backend.step, in_axes=(backend.in_axes(params), 0, 0))


def to_layout(backend: Backend, tree: Any) -> Any:
    """Converts a batch-first pytree to the backend's preferred batch layout."""
    return to_batch_last(tree) if backend.batch_axis == -1 else tree


def from_layout(backend: Backend, tree: Any) -> Any:
    """Converts a pytree in the backend's layout back to batch-first."""
    return to_batch_first(tree) if backend.batch_axis == -1 else tree


def vmap_step_in_layout(backend: Backend, params: Any) -> Callable[[Any, Any, jax.Array], Any]:
    """The batched step for arguments already in the backend's layout (see :func:`to_layout`).

    ``params`` here is the batch-first parameters, used only to derive the ``in_axes``.
    """
    if backend.batch_axis == -1:
        return jax.vmap(backend.step, in_axes=-1, out_axes=-1)
    return vmap_step(backend, params)
