"""The batched VLN runner's frame log: the first grounding frames of every episode.

Offline replays of the perception layer (the paper's Table III replays its logged depth frames
through the same cell selection and projection) need the frames the loop actually saw: sensed
depth, the instance image and the camera pose at each grounding query. The log is a fixed
buffer in the loop's carry, one slot per query, written only by querying, still-flying lanes.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from jaxfly.dynamics import QuadState
from jaxfly.world import camera


def empty(slots: int, lanes: int | None, intr: camera.Intrinsics, quads: QuadState) -> dict:
    """Buffers for ``slots`` frames of the first ``lanes`` lanes (None: all); {} for no slots.

    ``quads`` are the batch's states (their shapes and the pose's structure are read).
    """
    if not slots:
        return {}
    n = quads.position.shape[0] if lanes is None else min(lanes, quads.position.shape[0])
    pose = frame_pose_shape(quads)
    return {
        "depth": jnp.zeros((n, slots, intr.height, intr.width), jnp.float32),
        "instance": jnp.full((n, slots, intr.height, intr.width), -1, jnp.int32),
        "pose": jax.tree.map(lambda x: jnp.zeros((n, slots, *x.shape), x.dtype), pose),
        "logged": jnp.zeros((n, slots), bool),
    }


def frame_pose_shape(quads: QuadState) -> Any:
    """Shapes of one episode's camera pose (the mounted camera of the batch's states ``quads``)."""
    return jax.eval_shape(
        lambda q: camera.mounted_pose(q.position, q.quaternion, camera.VLN_MOUNT),
        jax.tree.map(lambda x: x[0], quads),
    )


def put(
    log: dict, slot: jax.Array, keep: jax.Array, instance: jax.Array, depth: jax.Array, pose: Any
) -> dict:
    """Writes this period's frames into ``slot`` for the lanes in ``keep`` (N,).

    Slots past the buffer are dropped (the log keeps the first queries), and so are lanes past
    the buffer's (the first lanes log).
    """
    lanes, slots = log["logged"].shape
    keep, instance, depth = keep[:lanes], instance[:lanes], depth[:lanes]
    pose = jax.tree.map(lambda x: x[:lanes], pose)
    keep = keep & (slot < slots)
    slot = jnp.minimum(slot, slots - 1)

    def one(buf: jax.Array, new: jax.Array) -> jax.Array:
        m = keep.reshape(keep.shape + (1,) * (new.ndim - 1))
        return buf.at[:, slot].set(jnp.where(m, new, buf[:, slot]))

    return {
        "depth": one(log["depth"], depth),
        "instance": one(log["instance"], instance),
        "pose": jax.tree.map(one, log["pose"], pose),
        "logged": one(log["logged"], keep),
    }
