"""Rays against a room layout: vertical walls on a floor polygon, a flat floor and ceiling.

Both the demo-world ray-caster (which paints the surfaces it hits) and the parallax
renderer (which only needs the depth) use `cast`. Coordinates are world metres with z up
from the floor; rays are unit vectors (..., 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EPS = 1e-9


@dataclass(frozen=True)
class Hits:
    """Where each ray first meets the room. `t` is the distance along the ray (inf where it
    meets nothing, e.g. a level ray from outside the polygon); `surface` is the wall index
    (edge i from vertex i to i+1), or -1 for the floor, -2 for the ceiling; `u` is the
    position along the wall edge in metres from vertex i (0 for floor/ceiling)."""

    t: np.ndarray
    surface: np.ndarray
    u: np.ndarray

    FLOOR = -1
    CEILING = -2


def cast(
    origin: tuple[float, float, float],
    rays: np.ndarray,
    polygon: list[tuple[float, float]] | np.ndarray,
    ceiling_height_m: float,
) -> Hits:
    """First hit of each ray from `origin` (x, y, z metres) with the room."""
    ox, oy, oz = origin
    shape = rays.shape[:-1]
    dx, dy, dz = (rays[..., k].reshape(-1) for k in range(3))
    n = dx.shape[0]
    ft = np.float32 if rays.dtype == np.float32 else np.float64
    t = np.full(n, np.inf, dtype=ft)
    surface = np.full(n, -3, dtype=np.int32)
    u_best = np.zeros(n, dtype=ft)
    poly = np.asarray(polygon, dtype=np.float64)
    # Walls, one edge at a time so memory stays O(rays), not O(rays x edges).
    for i in range(len(poly)):
        px, py = poly[i]
        ex, ey = poly[(i + 1) % len(poly)] - poly[i]
        denom = dx * ey - dy * ex
        ex, ey = ft(ex), ft(ey)
        with np.errstate(divide="ignore", invalid="ignore"):
            wx, wy = ft(px - ox), ft(py - oy)
            ti = (wx * ey - wy * ex) / denom
            ui = (wx * dy - wy * dx) / denom
        ok = (np.abs(denom) > _EPS) & (ti > _EPS) & (ui >= 0.0) & (ui <= 1.0) & (ti < t)
        t[ok] = ti[ok]
        surface[ok] = i
        u_best[ok] = ui[ok] * float(np.hypot(ex, ey))
    # Floor and ceiling: a wall hit beyond them means the ray hits them first.
    with np.errstate(divide="ignore", invalid="ignore"):
        tf = np.where(dz < -_EPS, ft(-oz) / dz, ft(np.inf))
        tc = np.where(dz > _EPS, ft(ceiling_height_m - oz) / dz, ft(np.inf))
    floor = tf < t
    t[floor] = tf[floor]
    surface[floor] = Hits.FLOOR
    u_best[floor] = 0.0
    ceil = tc < t
    t[ceil] = tc[ceil]
    surface[ceil] = Hits.CEILING
    u_best[ceil] = 0.0
    return Hits(t.reshape(shape), surface.reshape(shape), u_best.reshape(shape))


def equirect_rays(width: int, height: int, yaw_deg: float = 0.0) -> np.ndarray:
    """World unit rays (height, width, 3) of an equirectangular panorama whose middle column
    looks at world azimuth `yaw_deg` (DESIGN.md: column (0.5 - h/360) W looks at heading h)."""
    col = np.arange(width, dtype=np.float64) + 0.5
    row = np.arange(height, dtype=np.float64) + 0.5
    az = np.radians((0.5 - col / width) * 360.0 + yaw_deg)
    el = np.radians((0.5 - row / height) * 180.0)
    az_g, el_g = np.meshgrid(az, el)
    ce = np.cos(el_g)
    return np.stack([ce * np.cos(az_g), ce * np.sin(az_g), np.sin(el_g)], axis=-1)
