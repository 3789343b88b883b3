"""Reading RAPTOR checkpoints (the RLtools HDF5 format) into plain NumPy arrays.

The published checkpoint (``rl-tools/raptor``, also shipped as ``foundation_policy/blob/
checkpoint.h5`` by the PyPI package ``foundation-policy``) stores a sequential actor under
``actor/layers/{0,1,2}``: a dense layer (ReLU), a GRU with a learned initial hidden state and a
dense output layer (identity). Weights are ``(out, in)`` matrices, GRU gates are stacked r, z, n
along the rows. ``example/input`` / ``example/output`` hold the official test vectors
(sequence-first, GRU reset at t = 0).
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np

OBSERVATION_DIM = 22
HIDDEN_DIM = 16
ACTION_DIM = 4


@dataclasses.dataclass(frozen=True, eq=False)
class RaptorCheckpoint:
    """The actor's weights as NumPy arrays (RLtools layout) plus the optional test vectors.

    Attributes:
        dense0_w: Input layer weights, (16, 22). dense0_b: its bias, (16,).
        gru_w_ih: GRU input weights, (48, 16), gates r, z, n. gru_b_ih: (48,).
        gru_w_hh: GRU hidden weights, (48, 16). gru_b_hh: (48,).
        gru_h0: Learned initial hidden state, (16,).
        dense2_w: Output layer weights, (4, 16). dense2_b: its bias, (4,).
        example_input: Official test inputs (T, B, 22), or ``None``.
        example_output: Official test outputs (T, B, 4), or ``None``.
        name: The checkpoint's ``checkpoint_name`` attribute (or the file name).
        meta: The checkpoint's ``meta`` attribute, parsed (observation layout), or ``{}``.
        path: Where it was read from.
    """

    dense0_w: np.ndarray
    dense0_b: np.ndarray
    gru_w_ih: np.ndarray
    gru_b_ih: np.ndarray
    gru_w_hh: np.ndarray
    gru_b_hh: np.ndarray
    gru_h0: np.ndarray
    dense2_w: np.ndarray
    dense2_b: np.ndarray
    example_input: np.ndarray | None
    example_output: np.ndarray | None
    name: str
    meta: dict
    path: str


def default_checkpoint_path() -> Path:
    """The checkpoint that the PyPI package ``foundation-policy`` installs.

    Raises:
        FileNotFoundError: If the package is not installed or ships no checkpoint.
    """
    if importlib.util.find_spec("foundation_policy") is None:
        raise FileNotFoundError(
            "no RAPTOR checkpoint given and the package 'foundation-policy' is not installed: "
            "run `pip install foundation-policy` or pass --checkpoint PATH to a RAPTOR "
            "checkpoint.h5 (e.g. from rl-tools/raptor data/raptor-policy-checkpoint.tar.gz)"
        )
    package = importlib.resources.files("foundation_policy")
    path = Path(str(package.joinpath("blob", "checkpoint.h5")))
    if not path.is_file():
        raise FileNotFoundError(
            f"foundation-policy is installed but {path} is missing; reinstall it "
            "(`pip install --force-reinstall foundation-policy`) or pass --checkpoint PATH"
        )
    return path


def _dataset(group: object, *names: str) -> np.ndarray:
    node = group
    for name in names:
        if name not in node:  # type: ignore[operator]
            raise ValueError(
                f"not a RAPTOR checkpoint: {getattr(node, 'name', '?')} has no {name!r}"
            )
        node = node[name]  # type: ignore[index]
    return np.asarray(node[()], dtype=np.float32)  # type: ignore[index]


def _check_layer(layers: object, index: int, layer_type: str, activation: str | None) -> object:
    key = str(index)
    if key not in layers:  # type: ignore[operator]
        raise ValueError(f"not a RAPTOR checkpoint: actor/layers has no layer {key}")
    layer = layers[key]  # type: ignore[index]
    found = layer.attrs.get("type")
    if isinstance(found, bytes):
        found = found.decode()
    if found != layer_type:
        raise ValueError(f"RAPTOR checkpoint layer {key} must be {layer_type!r}, got {found!r}")
    if activation is not None:
        act = layer.attrs.get("activation_function")
        act = act.decode() if isinstance(act, bytes) else act
        if act != activation:
            raise ValueError(
                f"RAPTOR checkpoint layer {key} must use activation {activation}, got {act}"
            )
    return layer


def _expect_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if array.shape != shape:
        raise ValueError(f"RAPTOR checkpoint {name} must have shape {shape}, got {array.shape}")
    return array


def load_checkpoint(path: str | Path | None = None) -> RaptorCheckpoint:
    """Reads a RAPTOR checkpoint (RLtools HDF5) with h5py.

    Args:
        path: Path to ``checkpoint.h5``; ``None`` uses the one installed by ``foundation-policy``.

    Returns:
        The weights and, when present, the official test vectors.

    Raises:
        FileNotFoundError: If the file does not exist (the message says what to do).
        ValueError: If the file is not a RAPTOR Dense-GRU-Dense checkpoint of the expected sizes.
    """
    path = default_checkpoint_path() if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"RAPTOR checkpoint {str(path)!r} not found: pass --checkpoint PATH to an existing "
            "checkpoint.h5, or omit it to use the one installed by `pip install foundation-policy`"
        )
    try:
        handle = h5py.File(path, "r")
    except OSError as err:
        raise ValueError(
            f"{path} is not an HDF5 file ({err}); expected a RAPTOR checkpoint.h5"
        ) from err
    with handle as f:
        if "actor" not in f or "layers" not in f["actor"]:
            raise ValueError(f"not a RAPTOR checkpoint: {path} has no actor/layers group")
        layers = f["actor"]["layers"]
        d0 = _check_layer(layers, 0, "dense", "RELU")
        gru = _check_layer(layers, 1, "gru", None)
        d2 = _check_layer(layers, 2, "dense", "IDENTITY")
        h, o, a = HIDDEN_DIM, OBSERVATION_DIM, ACTION_DIM
        # field -> (layer, dataset, expected shape)
        table = {
            "dense0_w": (d0, "weights", (h, o)),
            "dense0_b": (d0, "biases", (h,)),
            "gru_w_ih": (gru, "weights_input", (3 * h, h)),
            "gru_b_ih": (gru, "biases_input", (3 * h,)),
            "gru_w_hh": (gru, "weights_hidden", (3 * h, h)),
            "gru_b_hh": (gru, "biases_hidden", (3 * h,)),
            "gru_h0": (gru, "initial_hidden_state", (h,)),
            "dense2_w": (d2, "weights", (a, h)),
            "dense2_b": (d2, "biases", (a,)),
        }
        weights = {}
        for field, (layer, dataset, shape) in table.items():
            array = _dataset(layer, dataset, "parameters")
            if len(shape) == 1 and array.ndim == 2 and array.shape[0] == 1:
                array = array[0]  # RLtools stores vectors as (1, n) matrices
            weights[field] = _expect_shape(f"{layer.name}/{dataset}", array, shape)
        example_input = example_output = None
        if "example" in f and "input" in f["example"] and "output" in f["example"]:
            example_input = np.asarray(f["example"]["input"][()], dtype=np.float32)
            example_output = np.asarray(f["example"]["output"][()], dtype=np.float32)
        attrs = f["actor"].attrs
        name = attrs.get("checkpoint_name", path.name)
        meta_raw = attrs.get("meta", "{}")
    name = name.decode() if isinstance(name, bytes) else str(name)
    meta_raw = meta_raw.decode() if isinstance(meta_raw, bytes) else str(meta_raw)
    try:
        meta = json.loads(meta_raw)
    except json.JSONDecodeError:
        meta = {}
    return RaptorCheckpoint(
        **weights,
        example_input=example_input,
        example_output=example_output,
        name=name,
        meta=meta,
        path=str(path),
    )
