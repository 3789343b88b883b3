"""Full traces of a few episodes of a VLN batch: every tick's pose, every goal, every answer.

The batch's metrics are O(1) per episode; a figure of one flight (the paper's Fig. 4 and Fig. 5)
needs more: the flown position and the bridge's setpoint at every 100 Hz tick, the goal the
supervisor holds after each camera period (and whether it was published then), and each
grounding answer with the pose of the frame it was asked about. ``VlnConfig.trace_episodes``
names the episodes (batch indices) that keep them, in fixed buffers of the loop's carry, so a
figure comes from the same flight as the tables instead of a second, separately compiled one.

Writes are unconditional; an ended episode's lane is frozen by the runner, so its rows after
``flight_time_s`` hold nothing of the flight and are cut by :func:`episode`.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.sim import vln_log
from jaxfly.sim.episode import TICK_HZ
from jaxfly.sim.vln_config import VlnConfig
from jaxfly.stack.supervisor_jax import SupervisorEvent
from jaxfly.world import camera


def empty(
    lanes: tuple[int, ...], periods: int, ticks: int, grounding_every: int, quads: Any
) -> dict:
    """Buffers for the episodes ``lanes`` (batch indices); {} when none.

    ``quads`` are the batch's states (the pose's structure is read from them).
    """
    if not lanes:
        return {}
    n, queries = len(lanes), math.ceil(periods / grounding_every)
    pose = vln_log.frame_pose_shape(quads)
    f = jnp.float32
    return {
        "position": jnp.zeros((n, periods * ticks, 3), f),
        "setpoint": jnp.zeros((n, periods * ticks, 3), f),
        "goal": jnp.zeros((n, periods, 3), f),
        "published": jnp.zeros((n, periods), bool),
        "asked": jnp.zeros((n, queries), bool),
        "cell": jnp.full((n, queries), -1, jnp.int32),
        "confidence": jnp.zeros((n, queries), f),
        "answer_goal": jnp.zeros((n, queries, 3), f),
        "valid": jnp.zeros((n, queries), bool),
        "stage": jnp.zeros((n, queries), jnp.int32),
        "pose": jax.tree.map(lambda x: jnp.zeros((n, queries, *x.shape), x.dtype), pose),
    }


def rows(lanes: tuple[int, ...], batched: Any) -> Any:
    """The traced lanes' rows of a batched pytree."""
    idx = jnp.asarray(lanes, jnp.int32)
    return jax.tree.map(lambda x: x[idx], batched)


def put_ticks(trace: dict, k: jax.Array, position: jax.Array, setpoint: jax.Array) -> dict:
    """Writes one camera period's ticks of the traced lanes: ``position``, ``setpoint``.

    The tick loop picks the traced lanes' rows (:func:`rows`) before stacking its ticks, so the
    loop's output, and both arguments, are (ticks, n, 3) however large the batch.
    """
    ticks = position.shape[0]

    def write(buf: jax.Array, new: jax.Array) -> jax.Array:
        rows_ = jnp.swapaxes(new, 0, 1).astype(buf.dtype)  # (n, ticks, 3)
        return jax.lax.dynamic_update_slice_in_dim(buf, rows_, k * ticks, 1)

    return {
        **trace,
        "position": write(trace["position"], position),
        "setpoint": write(trace["setpoint"], setpoint),
    }


def put_period(
    trace: dict,
    lanes: tuple[int, ...],
    k: jax.Array,
    goal: jax.Array,
    published: jax.Array,
) -> dict:
    """Writes the goal held after period ``k`` (N, 3) and whether it was published in it (N,)."""
    return {
        **trace,
        "goal": trace["goal"].at[:, k].set(rows(lanes, goal).astype(jnp.float32)),
        "published": trace["published"].at[:, k].set(rows(lanes, published)),
    }


def put_query(
    trace: dict,
    lanes: tuple[int, ...],
    slot: jax.Array,
    asked: jax.Array,
    event: SupervisorEvent,
    pose: camera.CameraPose,
) -> dict:
    """Writes grounding query ``slot``'s answers and frame poses where ``asked`` (a scalar)."""
    e = rows(lanes, event)

    def put(buf: jax.Array, new: jax.Array) -> jax.Array:
        return buf.at[:, slot].set(jnp.where(asked, new.astype(buf.dtype), buf[:, slot]))

    return {
        **trace,
        "asked": put(trace["asked"], jnp.broadcast_to(asked, e.cell.shape)),
        "cell": put(trace["cell"], e.cell),
        "confidence": put(trace["confidence"], e.confidence),
        "answer_goal": put(trace["answer_goal"], e.goal),
        "valid": put(trace["valid"], e.valid),
        "stage": put(trace["stage"], e.stage),
        "pose": jax.tree.map(put, trace["pose"], rows(lanes, pose)),
    }


def episode(traces: dict, i: int, flight_time_s: float, cfg: VlnConfig) -> dict:
    """Trace ``i`` (numpy; the i-th of ``cfg.trace_episodes``) cut at the episode's end.

    Returns:
        ``position``, ``setpoint`` (T, 3) for the ticks flown; ``goals``: the published goals in
        order; ``queries``: one dict per grounding query asked (``t`` [s], ``cell``,
        ``confidence``, ``goal``, ``valid``, ``stage`` and the frame's ``pose``); ``scene``
        and ``referent`` of the episode.
    """
    one = jax.tree.map(lambda x: np.asarray(x[i]), traces)
    ticks = max(1, int(round(flight_time_s * TICK_HZ)))
    periods = min(int(math.ceil(flight_time_s * cfg.camera_hz - 1e-9)), cfg.periods)
    goals = [one["goal"][k] for k in range(periods) if one["published"][k]]
    every = cfg.grounding_every
    queries = [
        {
            "t": q * every / cfg.camera_hz,
            "cell": int(one["cell"][q]),
            "confidence": float(one["confidence"][q]),
            "goal": one["answer_goal"][q],
            "valid": bool(one["valid"][q]),
            "stage": int(one["stage"][q]),
            "pose": jax.tree.map(lambda x, q=q: x[q], one["pose"]),
        }
        for q in range(one["asked"].shape[0])
        if one["asked"][q] and q * every < max(periods, 1)
    ]
    return {
        "position": one["position"][:ticks],
        "setpoint": one["setpoint"][:ticks],
        "goals": goals,
        "queries": queries,
        "scene": one["scene"],
        "referent": int(one["referent"]),
    }
