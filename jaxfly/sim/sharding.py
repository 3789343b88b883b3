"""Sharding the sweep's airframe axis over devices (and hosts) with ``jax.sharding``.

The sweep's problem arrays all have the airframe axis first. They are laid out over a 1-D device
mesh named ``"airframes"`` with :class:`jax.sharding.NamedSharding`; shared data (policy weights)
is replicated. Every episode is independent, so XLA partitions the vmapped rollout without any
communication, and each device computes exactly what it would compute unsharded.

Multi-host: every process builds the same host arrays from the same seed, and
:func:`jax.make_array_from_callback` hands each process the slices its local devices own;
results are gathered back with ``multihost_utils.process_allgather``.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "airframes"


def resolve_devices(spec: str) -> list[jax.Device]:
    """Devices named by ``--devices``: ``"all"`` (every device of every process) or a count.

    Raises:
        ValueError: For a malformed spec or more devices than exist.
    """
    devices = jax.devices()
    if spec == "all":
        return devices
    try:
        count = int(spec)
    except ValueError:
        raise ValueError(f"--devices must be 'all' or a positive integer, got {spec!r}") from None
    if not 1 <= count <= len(devices):
        raise ValueError(
            f"--devices {count}: only {len(devices)} {devices[0].platform} device(s) available"
        )
    return devices[:count]


def make_mesh(devices: list[jax.Device]) -> Mesh:
    """A 1-D mesh over ``devices`` with the axis ``"airframes"``."""
    return Mesh(np.asarray(devices), (AXIS,))


def padded_size(n: int, mesh: Mesh) -> int:
    """``n`` rounded up to a multiple of the mesh size."""
    size = mesh.size
    return -(-n // size) * size


def pad_leading(tree: Any, n_total: int) -> Any:
    """Pads every leaf's leading axis to ``n_total`` by repeating its last entry (host NumPy).

    The padding rows are real, valid problems (copies), so they cannot produce NaNs or slow paths;
    their results are dropped afterwards.
    """

    def pad(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        extra = n_total - x.shape[0]
        if extra <= 0:
            return x
        return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree)


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated_sharding(mesh: Mesh) -> NamedSharding:
    """A full copy on every device."""
    return NamedSharding(mesh, PartitionSpec())


def place(tree: Any, shardings: Any) -> Any:
    """Host arrays to global arrays with the given sharding (one, or a tree matching ``tree``).

    Works in single- and multi-process runs alike: each process supplies, from its full host
    copy, exactly the slices its own devices hold.
    """

    def put(x: Any, sharding: NamedSharding) -> jax.Array:
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    if isinstance(shardings, NamedSharding):
        return jax.tree_util.tree_map(lambda x: put(x, shardings), tree)
    return jax.tree_util.tree_map(put, tree, shardings)


def to_host(tree: Any) -> Any:
    """Global arrays back to host NumPy (all-gathered across processes when multi-host)."""
    if jax.process_count() > 1:
        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree_util.tree_map(np.asarray, tree)


def maybe_initialize_distributed(
    enabled: bool,
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> None:
    """Joins JAX's distributed runtime (one process per host) when asked to.

    With no explicit arguments JAX detects the cluster (SLURM, Open MPI, ...); otherwise pass the
    coordinator ``host:port``, the process count and this process's id. Every process runs the
    same sweep command; sampling is deterministic, so all hold the same host arrays.
    """
    if enabled:
        jax.distributed.initialize(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )
