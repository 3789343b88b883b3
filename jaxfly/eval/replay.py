"""Offline replays of logged grounding frames: the paper's Tables III and IV.

The paper replays its onboard flight logs through the flight's cell selection and projection;
here the frames are those the batched runner logged in the replay flights (sensed D435i depth
with its defects, the instance image, the camera pose at each grounding query).

Table III (grounding resolution): for every logged frame with the referent in view, each mode
(1x1, 3x3, 5x5 grid and the single pixel) selects where the referent is, through the oracle's
commitment model: the true cell with the oracle's ``p_modal_region``, else a wrong cell as the
oracle draws it (a neighbour with ``p_neighbour``); the pixel mode reads the referent's visible
centroid, or a uniformly random pixel on a wrong commitment. One random draw decides right or
wrong for every mode in a frame, so the modes are compared pairwise. The selection is then
projected by the flight's own :func:`jaxfly.grounding.project.project_cell` /
``project_pixel`` (altitude band 0, as in flight). A goal is *valid* when the projection is
valid and lands within the tolerance (horizontal) of the referent's footprint; *jitter* is the
mean distance between the goals of consecutive valid frames of one flight.

Table IV (region selection by prompt): every logged frame is asked, through the oracle, for
each referent in turn (the frames are identical, only the prompt changes): the not-visible
share, the modal region of the committed answers and its share.
"""

from __future__ import annotations

import functools
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np

from jaxfly.grounding.grid import GRID_MODES, cell_name
from jaxfly.grounding.oracle import OracleParams, oracle_query, oracle_sample, true_cell
from jaxfly.grounding.project import make_projection_params, project_cell, project_pixel
from jaxfly.world import camera, geometry
from jaxfly.world.scene import REFERENTS, class_id

MODES = ("1x1", "3x3", "5x5", "pixel")
TOLERANCE_M = 0.5
HOVER_M = 0.1  # camera moved less than this between two frames: the vehicle held still
# The paper's reading of its single-pixel result: the referent reads little depth (low texture,
# reflective). The second Table III variant drops this share of the referent's pixels.
LOW_TEXTURE_INVALID = 0.85
MIN_PIXELS = 20  # the oracle's "in view" threshold (VlnConfig.oracle_min_pixels)


def _flat_frames(frames: dict) -> dict:
    """The logged frames as one list: (M, ...) arrays with the flight index of each."""
    logged = np.asarray(frames["logged"])
    flight, slot = np.nonzero(logged)
    pick = lambda x: np.asarray(x)[flight, slot]  # noqa: E731
    return {
        "flight": flight,
        "slot": slot,
        "depth": pick(frames["depth"]),
        "instance": pick(frames["instance"]),
        "pose": jax.tree.map(pick, frames["pose"]),
        "scene": jax.tree.map(lambda x: np.asarray(x)[flight], frames["scene"]),
        "referent": np.asarray(frames["referent"])[flight],
    }


def _select_and_project(
    oracle: OracleParams,
    intr: camera.Intrinsics,
    key: jax.Array,
    depth: jax.Array,
    instance: jax.Array,
    pose: camera.CameraPose,
    scene: object,
    referent: jax.Array,
    referent_invalid: jax.Array | float = 0.0,
) -> dict:
    """Every mode's goal on one frame (valid flag, goal, horizontal error to the footprint).

    ``referent_invalid`` of the referent's pixels lose their depth first (a low-texture one).
    """
    proj = make_projection_params(altitude_band_m=0.0)
    mask = instance == referent
    k_right, k_where, k_texture = jax.random.split(key, 3)
    lost = mask & (jax.random.uniform(k_texture, mask.shape) < referent_invalid)
    depth = jnp.where(lost, 0.0, depth)
    right = jax.random.uniform(k_right) < oracle.p_modal_region
    told = oracle.replace(p_not_visible_present=0.0, p_modal_region=jnp.where(right, 1.0, 0.0))
    out = {}
    for mode in MODES:
        if mode == "pixel":
            h, w = mask.shape
            weight = mask.astype(jnp.float32) / jnp.maximum(jnp.sum(mask), 1)
            centroid = jnp.stack(
                [jnp.sum(weight * jnp.arange(w)[None, :]), jnp.sum(weight * jnp.arange(h)[:, None])]
            )
            size = jnp.asarray([intr.width, intr.height], jnp.float32)
            anywhere = jax.random.uniform(k_where, (2,)) * size - 0.5
            pixel = jnp.where(right, centroid, anywhere)
            p = project_pixel(proj, intr, depth, pixel, pose)
        else:
            grid = GRID_MODES[mode]
            cell, _ = true_cell(mask, grid, min_pixels=1)
            cell = oracle_sample(told, k_where, cell, True, grid.n_cells, grid.cols)[0]
            p = project_cell(proj, intr, depth, cell, pose, grid)
        error = geometry.footprint_distance(scene, referent, jnp.nan_to_num(p.goal, nan=1e6))
        out[mode] = {"valid": p.valid, "goal": p.goal, "error": jnp.where(p.valid, error, jnp.inf)}
    return out


def _mode_row(mode: str, r: dict, f: dict, tolerance_m: float) -> dict:
    """One Table III row from the goals of every frame in one mode."""
    m = len(f["flight"])
    good = np.asarray(r["valid"]) & (np.asarray(r["error"]) <= tolerance_m)
    moved = np.linalg.norm(np.diff(np.asarray(f["pose"].position), axis=0), axis=1)
    pairs = [
        (float(np.linalg.norm(r["goal"][i] - r["goal"][i - 1])), moved[i - 1] < HOVER_M)
        for i in range(1, m)
        if f["flight"][i] == f["flight"][i - 1] and r["valid"][i] and r["valid"][i - 1]
    ]
    held = [d for d, still in pairs if still]
    valid = np.asarray(r["valid"])
    return {
        "grid": mode,
        "frames": m,
        "depth_valid_rate": float(np.mean(valid)),
        "valid_goal_rate": float(np.mean(good)),
        "jitter_m": float(np.mean([d for d, _ in pairs])) if pairs else None,
        "hover_jitter_m": float(np.mean(held)) if held else None,
        "hover_pairs": len(held),
        "median_error_m": float(np.median(r["error"][valid])) if np.any(valid) else None,
    }


def grid_ablation(
    frames: dict, intr: camera.Intrinsics, oracle: OracleParams, seed: int,
    tolerance_m: float = TOLERANCE_M,
) -> dict:  # fmt: skip
    """Table III on the logged frames: per mode, valid-goal rate, depth-valid rate, jitter.

    Twice: on the frames as sensed, and with a low-texture referent (``LOW_TEXTURE_INVALID`` of
    its pixels without depth, the same selection draws). ``jitter_m`` takes every pair of
    consecutive valid frames of a flight (the vehicle's own motion included); ``hover_jitter_m``
    only the pairs between which the camera moved less than ``HOVER_M`` (the selection's own).
    """
    f = _flat_frames(frames)
    in_view = np.sum(f["instance"] == f["referent"][:, None, None], axis=(1, 2)) >= MIN_PIXELS
    f = {k: jax.tree.map(lambda x, m=in_view: x[m], v) for k, v in f.items()}
    m = len(f["flight"])
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(jnp.arange(m))
    out = {"frames_with_referent": m, "tolerance_m": tolerance_m, "hover_m": HOVER_M}
    # One program for both variants: the invalid share is an argument, not a constant.
    one = functools.partial(_select_and_project, oracle, intr)
    ablate = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, None)))
    for name, invalid in (("rows", 0.0), ("rows_low_texture", LOW_TEXTURE_INVALID)):
        if not m:
            out[name] = [{"grid": mode, "frames": 0} for mode in MODES]
            continue
        args = (keys, f["depth"], f["instance"], f["pose"], f["scene"], f["referent"])
        res = jax.device_get(ablate(*args, jnp.float32(invalid)))
        out[name] = [_mode_row(mode, res[mode], f, tolerance_m) for mode in MODES]
    out["low_texture_invalid"] = LOW_TEXTURE_INVALID
    return out


def _ask_all(oracle: OracleParams, key: jax.Array, instance: jax.Array, scene: object) -> tuple:
    """The oracle's 3x3 answer on one frame for each referent of :data:`REFERENTS`.

    Returns:
        (answered cell, -1: not visible; true cell; referent in view), each (len(REFERENTS),).
    """
    grid = GRID_MODES["3x3"]
    answers = []
    for i, name in enumerate(REFERENTS):
        of_class = scene.instance_mask & (scene.instance_class == class_id(name))
        mask = (instance >= 0) & of_class[jnp.maximum(instance, 0)]
        answers.append(oracle_query(oracle, jax.random.fold_in(key, i), mask, grid, MIN_PIXELS))
    return tuple(
        jnp.stack([getattr(a, f) for a in answers]) for f in ("cell", "true_cell", "present")
    )


def modal_cell(cells: np.ndarray) -> tuple[int | None, float | None]:
    """The most common cell and its share (None, None for no cells)."""
    if not cells.size:
        return None, None
    cell, count = Counter(cells.tolist()).most_common(1)[0]
    return int(cell), count / cells.size


def region_selection(frames: dict, oracle: OracleParams, seed: int) -> dict:
    """Table IV on the logged frames: per prompted referent, not-visible share and modal region.

    Beside each: where the referent really is (the modal true cell over the frames that show
    it) and in how many frames it is in view at all, so the oracle's rates can be told apart
    from the geometry.
    """
    f = _flat_frames(frames)
    m = len(f["flight"])
    grid = GRID_MODES["3x3"]
    if not m:
        return {"frames": 0, "rows": []}
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed + 7), i))(jnp.arange(m))
    ask = jax.jit(jax.vmap(functools.partial(_ask_all, oracle)))
    answered, truth, present = (np.asarray(x) for x in ask(keys, f["instance"], f["scene"]))
    rows = []
    for i, name in enumerate(REFERENTS):
        modal, share = modal_cell(answered[:, i][answered[:, i] >= 0])
        where, _ = modal_cell(truth[:, i][present[:, i]])
        rows.append(
            {
                "referent": name,
                "frames": m,
                "in_view_rate": float(np.mean(present[:, i])),
                "true_region": None if where is None else cell_name(grid, where),
                "not_visible": float(np.mean(answered[:, i] < 0)),
                "modal_region": None if modal is None else cell_name(grid, modal),
                "share": share,
            }
        )
    return {"frames": m, "rows": rows}
