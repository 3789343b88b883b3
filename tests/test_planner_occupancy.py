"""Occupancy map: rasterisation, inflation, look-ups and depth fusion.

Rasterisation against exact distances, inflation against scipy, the look-up rules, and fusion
from synthetic depth images of a known wall.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage

from jaxfly.planner import occupancy, raycast, wavefront
from jaxfly.planner.config import Capacities, EgoConfig
from jaxfly.planner.occupancy import MapConfig
from jaxfly.world import camera, geometry, rendering, scene

RES = 0.1
SHAPE = (60, 40, 30)
ORIGIN = np.array([-0.5, -2.0, -0.5], np.float32)


@pytest.fixture(scope="module")
def primitives() -> scene.Scene:
    return scene.make_scene(
        cylinders=[[1.03, 0.27, 0.33, 0.0, 2.0], [3.5, -1.0, 0.21, 0.4, 1.5]],
        boxes=[[2.2, 0.9, 1.0, 0.6, 0.06, 0.8, 0.7]],
    )


def _centres() -> np.ndarray:
    idx = np.stack(np.meshgrid(*[np.arange(s) for s in SHAPE], indexing="ij"), -1)
    return ORIGIN + (idx + 0.5) * RES


def test_rasterize_is_conservative_and_tight(primitives: scene.Scene) -> None:
    occ = np.asarray(
        jax.jit(geometry.rasterize, static_argnums=(2, 3))(
            primitives, jnp.asarray(ORIGIN), SHAPE, RES
        )
    )
    sdf = np.asarray(
        jax.jit(geometry.distances)(primitives, jnp.asarray(_centres().reshape(-1, 3)))
    ).reshape(SHAPE)
    half_diag = RES * np.sqrt(3) / 2
    assert np.all(occ[sdf < 0.0]), "a voxel whose centre is inside a primitive must be occupied"
    assert not np.any(occ[sdf > half_diag + 1e-6]), (
        "a voxel farther than its half diagonal must be free"
    )
    assert occ.sum() > 100


def test_dilate_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    grid = rng.random((17, 13, 9)) < 0.03
    got = np.asarray(occupancy.dilate(jnp.asarray(grid), 2))
    want = scipy.ndimage.binary_dilation(grid, structure=np.ones((5, 5, 5), bool))
    np.testing.assert_array_equal(got, want)


def test_free_voxels_keep_the_inflation_distance(primitives: scene.Scene) -> None:
    cfg = MapConfig(
        resolution=RES, shape=SHAPE, inflation=0.2, ceiling_height=10.0, ground_height=-10.0
    )
    grid = jax.jit(occupancy.grid_from_scene, static_argnums=0)(
        cfg, primitives, jnp.asarray(ORIGIN)
    )
    rng = np.random.default_rng(1)
    lo, hi = ORIGIN, ORIGIN + np.array(SHAPE) * RES
    pts = rng.uniform(lo, hi, size=(20000, 3)).astype(np.float32)
    free = ~np.asarray(jax.jit(occupancy.is_occupied)(grid, jnp.asarray(pts)))
    sdf = np.asarray(jax.jit(geometry.distances)(primitives, jnp.asarray(pts[free])))
    assert free.sum() > 10000
    assert sdf.min() >= 0.2 - 1e-5, "a point in a free voxel is at least the inflation away"
    # The same lookups with the points given axis-major (the optimiser's layout).
    rows = jax.jit(occupancy.is_occupied_axis_major)(grid, jnp.asarray(pts.T))
    np.testing.assert_array_equal(~np.asarray(rows), free)


def test_lookup_rules() -> None:
    cfg = MapConfig(
        resolution=RES, shape=SHAPE, inflation=0.0, ground_height=0.0, ceiling_height=2.0
    )
    grid = occupancy.grid_from_scene(cfg, scene.make_scene(), jnp.asarray(ORIGIN))
    pts = jnp.array(
        [[1.0, 0.0, 1.0], [1.0, 0.0, -0.05], [1.0, 0.0, 2.0], [-0.6, 0.0, 1.0], [1.0, 2.05, 1.0]]
    )
    np.testing.assert_array_equal(occupancy.is_occupied(grid, pts), [False, True, True, True, True])
    np.testing.assert_array_equal(
        occupancy.is_occupied_axis_major(grid, pts.T), [False, True, True, True, True]
    )


def test_recenter_moves_contents() -> None:
    cfg = MapConfig(resolution=RES, shape=(20, 20, 10))
    m = occupancy.empty_map(cfg, jnp.zeros(3))
    marked = m.replace(log_odds=m.log_odds.at[12, 7, 3].set(2.0))
    world = marked.origin + (jnp.array([12, 7, 3]) + 0.5) * RES
    moved = occupancy.recenter(cfg, marked, jnp.array([0.3, -0.2, 0.1]))
    idx = tuple(np.asarray(occupancy.voxel_index(moved.origin, RES, world)))
    assert float(moved.log_odds[idx]) == 2.0
    assert int(jnp.sum(moved.log_odds == 2.0)) == 1
    # Voxels that entered the window are unknown.
    assert float(moved.log_odds[-1, 0, -1]) == pytest.approx(cfg.unknown)


WALL_X = 2.95  # wall front face mid-voxel, so endpoint voxels are unambiguous


@pytest.fixture(scope="module")
def fused() -> dict:
    wall = scene.make_scene(boxes=[[WALL_X + 0.1, 0.0, 1.0, 0.1, 1.6, 1.0, 0.0]])
    intr = camera.EGO_DEPTH_640X480.scaled(0.125)  # 80 x 60 pixels
    cfg = MapConfig(resolution=RES, shape=SHAPE, inflation=0.0, pixel_skip=1)
    cam_pos = jnp.array([0.02, 0.03, 1.01], jnp.float32)
    cam_rot = jnp.asarray(camera.FORWARD_CAMERA_ROTATION)  # body = world: looking along +x
    depth = rendering.render_depth(wall, cam_pos, cam_rot, intr)
    m0 = occupancy.LogOddsMap(log_odds=jnp.full(SHAPE, cfg.unknown), origin=jnp.asarray(ORIGIN))
    fuse = jax.jit(raycast.fuse_depth, static_argnums=(0, 5))
    maps = [m0]
    for _ in range(6):
        maps.append(fuse(cfg, maps[-1], depth, cam_pos, cam_rot, intr))
    return dict(
        maps=maps,
        depth=np.asarray(depth),
        cfg=cfg,
        intr=intr,
        cam_pos=np.asarray(cam_pos),
        cam_rot=np.asarray(cam_rot),
    )


def _endpoint_voxels(f: dict) -> set:
    """Independent back-projection of the depth image (numpy)."""
    intr, cfg = f["intr"], f["cfg"]
    out = set()
    for v in range(cfg.image_margin, intr.height - cfg.image_margin):
        for u in range(cfg.image_margin, intr.width - cfg.image_margin):
            d = f["depth"][v, u]
            if not (cfg.min_depth <= d <= cfg.max_ray_length):
                continue
            pc = np.array([(u - intr.cx) / intr.fx * d, (v - intr.cy) / intr.fy * d, d])
            pw = f["cam_rot"] @ pc + f["cam_pos"]
            out.add(tuple(np.floor((pw - ORIGIN) / RES).astype(int)))
    return out


def test_depth_fusion_marks_the_wall(fused: dict) -> None:
    cfg = fused["cfg"]
    expected = _endpoint_voxels(fused)
    assert len(expected) > 300
    occ5 = np.asarray(fused["maps"][5].log_odds > cfg.occupied)
    occ6 = np.asarray(fused["maps"][6].log_odds > cfg.occupied)
    assert not occ5.any(), "from unknown, six hit frames are needed to cross the threshold"
    got = set(map(tuple, np.argwhere(occ6)))
    recall = len(got & expected) / len(expected)
    precision = len(got & expected) / max(len(got), 1)
    assert recall > 0.95 and precision > 0.95, (recall, precision)
    wall_slab = int(np.floor((WALL_X - ORIGIN[0]) / RES))
    assert {g[0] for g in got} == {wall_slab}


def test_depth_fusion_clears_free_space_and_leaves_the_unseen(fused: dict) -> None:
    cfg = fused["cfg"]
    lo = np.asarray(fused["maps"][6].log_odds)
    # Straight ahead of the camera, between it and the wall: observed free, clamped low.
    ahead = [
        tuple(np.floor((np.array([x, 0.03, 1.01]) - ORIGIN) / RES).astype(int))
        for x in np.arange(0.5, 2.7, 0.1)
    ]
    assert all(lo[i] == pytest.approx(cfg.clamp_min) for i in ahead)
    # Behind the wall and outside the view: never observed.
    behind = tuple(np.floor((np.array([4.5, 0.0, 1.0]) - ORIGIN) / RES).astype(int))
    assert lo[behind] == pytest.approx(cfg.unknown)
    grid = occupancy.inflate(dataclasses.replace(cfg, inflation=0.1), fused["maps"][6])
    assert bool(occupancy.is_occupied(grid, jnp.array([WALL_X - 0.1, 0.0, 1.0])))
    assert not bool(occupancy.is_occupied(grid, jnp.array([2.0, 0.0, 1.0])))


MAST = (2.05, 0.05, 0.009)  # x, y, radius [m]: a tripod's 1.8 cm mast, inside one voxel column


@pytest.mark.parametrize("frame_rule, enters", [("majority", False), ("hit_wins", True)])
def test_a_thin_mast_enters_the_map_only_when_a_hit_wins(frame_rule: str, enters: bool) -> None:
    # Most rays through the mast's voxels pass beside it to the wall behind: under EGO's
    # majority rule those misses outvote the few hits every frame; under OctoMap's rule the
    # hits win, and six frames make the mast occupied.
    x, y, radius = MAST
    mast_and_wall = scene.make_scene(
        cylinders=[[x, y, radius, 0.0, 2.0]], boxes=[[3.6, 0.0, 1.0, 0.1, 1.6, 1.0, 0.0]]
    )
    intr = camera.D435I_COLOUR_640X480.strided(2, 1)  # the lab map's rays (319 x 239)
    cfg = MapConfig(resolution=RES, shape=SHAPE, frame_rule=frame_rule, pixel_skip=1)
    cam_pos = jnp.array([0.02, 0.03, 1.01], jnp.float32)
    cam_rot = jnp.asarray(camera.FORWARD_CAMERA_ROTATION)
    depth = rendering.render_depth(mast_and_wall, cam_pos, cam_rot, intr)
    log_map = occupancy.LogOddsMap(jnp.full(SHAPE, cfg.unknown), jnp.asarray(ORIGIN))
    fuse = jax.jit(raycast.fuse_depth, static_argnums=(0, 5))
    for _ in range(6):
        log_map = fuse(cfg, log_map, depth, cam_pos, cam_rot, intr)
    occupied = np.asarray(log_map.log_odds > cfg.occupied)
    column = tuple(np.floor((np.array([x, y]) - ORIGIN[:2]) / RES).astype(int))
    heights = np.arange(0.8, 1.25, 0.1)  # in view, where the rays run nearly level
    mast = [occupied[column + (int((z - ORIGIN[2]) / RES),)] for z in heights]
    assert all(mast) if enters else not any(mast), (frame_rule, mast)
    wall_slab = int(np.floor((3.5 - ORIGIN[0]) / RES))
    assert occupied[wall_slab].sum() > 300, "the wall behind enters the map under either rule"


def test_an_unknown_frame_rule_is_rejected() -> None:
    with pytest.raises(ValueError, match="frame_rule must be one of"):
        MapConfig(frame_rule="octomap")


def test_a_layer_of_a_shared_stack_reads_like_its_own_map() -> None:
    # plan_batch's lanes read one stack of maps by layer; every lookup and search window must
    # be the one of that map alone, also under vmap (lanes of different layers).

    rng = np.random.default_rng(5)
    stack = jnp.asarray(rng.random((3, 40, 36, 20)) < 0.1)
    origin = jnp.asarray([-2.0, -1.8, 0.0])

    def grid(occupied: jax.Array, layer: jax.Array | None = None) -> occupancy.OccupancyGrid:
        return occupancy.OccupancyGrid(
            occupied=occupied,
            origin=origin,
            ground=jnp.asarray(0.1),
            ceiling=jnp.asarray(1.8),
            layer=layer,
        )

    points = jnp.asarray(rng.uniform([-2.5, -2.3, -0.2], [2.5, 2.3, 2.2], (3, 200, 3)))
    layers = jnp.arange(3)
    lookup = jax.vmap(lambda pts, k: occupancy.is_occupied(grid(stack, k), pts))
    got = jax.jit(lookup)(points, layers)
    for k in range(3):
        np.testing.assert_array_equal(got[k], occupancy.is_occupied(grid(stack[k]), points[k]))
    cfg = EgoConfig(capacities=Capacities(search_window=(8, 8, 4)))
    coarse = jax.vmap(lambda occ: wavefront.coarse_map(cfg, grid(occ)))(stack)
    centers = points[:, 0]

    def window(center: jax.Array, k: jax.Array) -> tuple:
        shared = wavefront.CoarseMap(coarse.free, origin, cell=coarse.cell, layer=k)
        return wavefront.free_window(cfg, shared, center)[:2]

    free, corner = jax.jit(jax.vmap(window))(centers, layers)
    for k in range(3):
        own = wavefront.CoarseMap(coarse.free[k], origin, cell=coarse.cell)
        want_free, want_corner = wavefront.free_window(cfg, own, centers[k])[:2]
        np.testing.assert_array_equal(free[k], want_free)
        np.testing.assert_allclose(corner[k], want_corner, atol=1e-6)  # float32 rounding
    with pytest.raises(ValueError, match="stack of maps"):
        occupancy.is_occupied(grid(stack[0], jnp.asarray(0)), points[0])
    with pytest.raises(ValueError, match="read a stack"):
        own = wavefront.CoarseMap(coarse.free[0], origin, cell=coarse.cell, layer=jnp.asarray(0))
        wavefront.free_window(cfg, own, centers[0])
