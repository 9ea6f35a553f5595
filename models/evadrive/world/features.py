"""The feature encoder: a world.Scene -> the inputs of one gRPC scene (README §1, §16), numpy only.

Public API:
- `encode(scene) -> {"ego_status": [8], "history": [4, 3], "image_features": [L, D_f]}`, float32,
  with L = 32 tokens of D_f = 32 (the `demo` config's sizes).
- `bev(scene) -> [C, H, W]` the rasterised bird's-eye view the tokens are cut from (C = 8,
  H = 128 rows along x, W = 64 columns along y), for pictures and tests.
- `CHANNELS`, `EXTENT`, `RES`: the raster's documented layout.

The fixed projection (README §16): the raster covers x in [-8, 56) m, y in [-16, 16) m at 0.5 m
per pixel. It is cut into 8 x 4 patches of 8 m x 8 m (token l = 4 ix + iy, ix = 0..7 from
the rear, iy = 0..3 from the right); each patch is average-pooled to 2 x 2 cells of 4 m x 4 m,
and token feature f = 4 c + 2 sx + sy holds channel c's mean over cell (sx along x, sy along y),
a value in [0, 1].
"""
from __future__ import annotations

import numpy as np

from evadrive.world.world import TIME_GRID, Scene, project

CHANNELS = ("drivable", "route", "lane_centres", "oncoming_lanes", "vehicles_t0", "vehicles_t1",
            "vehicles_t2", "static")
EXTENT = ((-8.0, 56.0), (-16.0, 16.0))     # (x range, y range), m
RES = 0.5                                  # m per pixel
PATCHES = (8, 4)                           # along x, along y
CELLS = (2, 2)                             # pooled cells per patch
N_TOKENS = PATCHES[0] * PATCHES[1]
D_FEATURE = len(CHANNELS) * CELLS[0] * CELLS[1]


def _grid():
    xs = np.arange(EXTENT[0][0], EXTENT[0][1], RES) + RES / 2
    ys = np.arange(EXTENT[1][0], EXTENT[1][1], RES) + RES / 2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)     # [H, W, 2]


_GRID = _grid()


def _in_boxes(pts: np.ndarray, xyh: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Whether pts [H, W, 2] lie in any of the boxes xyh [A, 3] with (length, width) size [A, 2]."""
    if len(xyh) == 0:
        return np.zeros(pts.shape[:-1], dtype=bool)
    rel = pts[None] - xyh[:, None, None, :2]
    c, s = np.cos(xyh[:, 2])[:, None, None], np.sin(xyh[:, 2])[:, None, None]
    lon = rel[..., 0] * c + rel[..., 1] * s
    lat = -rel[..., 0] * s + rel[..., 1] * c
    inside = (np.abs(lon) <= size[:, 0, None, None] / 2) & (np.abs(lat) <= size[:, 1, None, None] / 2)
    return inside.any(0)


def _crop(line, cum, lo=-30.0, hi=100.0):
    """The part of a polyline within arc length [lo, hi] (the raster is at most ~70 m away)."""
    k = (cum >= lo) & (cum <= hi)
    return line[k], cum[k]


def bev(scene: Scene) -> np.ndarray:
    g = _GRID
    # a scene from another source (highway.adapter.SimScene, README §16a) rasterises its own map layers
    layers = list(scene.map_layers(g)) if hasattr(scene, "map_layers") else _map_layers(scene, g)
    movers = ~scene.agent_static
    for t in (0.0, 1.0, 2.0):
        i = int(round(t / (TIME_GRID[1] - TIME_GRID[0])))
        layers.append(_in_boxes(g, scene.agents[movers, i], scene.agent_size[movers]))
    layers.append(_in_boxes(g, scene.agents[scene.agent_static, 0], scene.agent_size[scene.agent_static]))
    return np.stack(layers).astype(np.float32)


def _map_layers(scene: Scene, g: np.ndarray) -> list:
    """The synthetic world's drivable, route, lane-centre and oncoming-lane masks [H, W]."""
    s, d = project(*_crop(scene.ref, scene.ref_cum), g)
    on_road = (d >= scene.road_d[0]) & (d <= scene.road_d[1])
    rline, rcum = _crop(scene.route, scene.route_cum)
    rs, rd = project(rline, rcum, g)
    route = (np.abs(rd) <= 1.75) & (rs >= -2.0)
    off = scene.lane_offsets
    same = off[scene.lane_dirs > 0]
    onc = off[scene.lane_dirs < 0]
    centres = on_road & (np.abs(d[..., None] - same).min(-1) <= 0.5)
    oncoming = on_road & (np.abs(d[..., None] - onc).min(-1) <= 1.75) if len(onc) else np.zeros_like(on_road)
    return [on_road, route, centres, oncoming]


def tokens(raster: np.ndarray) -> np.ndarray:
    """[C, H, W] raster -> [L, D_f] tokens by the fixed projection of the module docstring."""
    C, H, W = raster.shape
    px, py = PATCHES
    cx, cy = CELLS
    r = raster.reshape(C, px, cx, H // (px * cx), py, cy, W // (py * cy)).mean((3, 6))   # [C, px, cx, py, cy]
    return r.transpose(1, 3, 0, 2, 4).reshape(px * py, C * cx * cy).astype(np.float32)


# --- the fine layer (issue 34, README §5b, §16) ----------------------------------------------
# What a BEV backbone with an occupancy head would add: the map and the other vehicles'
# predicted occupancy at each of the plan's pose times, at 1 m, over the same extent. Each token
# keeps its 32 coarse features and appends its 8 m x 8 m patch of the fine raster (8 x 8 cells
# of 1 m, channel-major), so the fine encoding extends the coarse one: its first 32 features
# are `tokens(bev(scene))` exactly.
FINE_CHANNELS = ("drivable", "route") + tuple(f"vehicles_t{p + 1}" for p in range(8)) + ("static", "lane_centres")
FINE_RES = 1.0
FINE_TIMES = tuple(0.5 * (p + 1) for p in range(8))        # the plan's pose times, s
FINE_PATCH = (int(8 / FINE_RES), int(8 / FINE_RES))         # cells per token, along x and y
D_FINE = D_FEATURE + len(FINE_CHANNELS) * FINE_PATCH[0] * FINE_PATCH[1]
# README §5b's declaration of this layout is config.DEMO's `critic`; test_features checks they agree.


def _fine_grid():
    xs = np.arange(EXTENT[0][0], EXTENT[0][1], FINE_RES) + FINE_RES / 2
    ys = np.arange(EXTENT[1][0], EXTENT[1][1], FINE_RES) + FINE_RES / 2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)


_FINE_GRID = _fine_grid()


def fine_bev(scene: Scene) -> np.ndarray:
    """[12, 64, 32] raster of FINE_CHANNELS at 1 m (rows along x from the rear, columns along y
    from the right)."""
    g = _FINE_GRID
    layers = list(scene.map_layers(g)) if hasattr(scene, "map_layers") else _map_layers(scene, g)
    drivable, route, centres = layers[0], layers[1], layers[2]
    movers = ~scene.agent_static
    out = [drivable, route]
    for t in FINE_TIMES:
        out.append(_in_boxes(g, scene.agents_at(t)[movers], scene.agent_size[movers]))
    out.append(_in_boxes(g, scene.agents[scene.agent_static, 0], scene.agent_size[scene.agent_static]))
    out.append(centres)
    return np.stack(out).astype(np.float32)


def fine_tokens(raster: np.ndarray) -> np.ndarray:
    """[C, H, W] fine raster -> [L, C ph pw]: token l = 4 ix + iy holds its patch, channel-major
    (README §5b's layout with W / pw = 4)."""
    C, H, W = raster.shape
    ph, pw = FINE_PATCH
    r = raster.reshape(C, H // ph, ph, W // pw, pw).transpose(1, 3, 0, 2, 4)
    return r.reshape((H // ph) * (W // pw), C * ph * pw).astype(np.float32)


def encode(scene: Scene, fine: bool = False) -> dict:
    """The inputs of one scene; `fine` appends the fine layer (D_f = D_FINE, the gather demo)."""
    image = tokens(bev(scene))
    if fine:
        image = np.concatenate([image, fine_tokens(fine_bev(scene))], 1)
    return {"ego_status": scene.ego_status.astype(np.float32),
            "history": scene.history.astype(np.float32),
            "image_features": image}


def for_model(image_features: np.ndarray, d_image: int) -> np.ndarray:
    """The first d_image features: a fine encoding serves a coarse model too (it extends it)."""
    if image_features.shape[-1] < d_image:
        raise ValueError(f"features of width {image_features.shape[-1]} for a model reading {d_image}")
    return image_features[..., :d_image]
