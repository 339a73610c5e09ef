"""Parallax benchmark on ZInD's same-room panorama pairs: `python -m bench.parallax`.

For each pair (A, B) of panoramas of one room (with a layout), and 12 world headings, it
compares B's real view with three views rendered from A: unmoved (A's own centre,
rotation only), moved 0.5 m towards B with layout parallax (the renderer's design range),
and moved all the way to B (beyond that range, for information). Metrics: normalised
cross-correlation of the blurred grey images, and verified SIFT matches (Lowe ratio 0.75,
one match per keypoint of B, then inliers of a RANSAC fundamental matrix, 1.5 px;
fewer than 10 inliers count as 0).
Rooms are measured in parallel processes (one per core), each panorama's own views once per
room. Writes bench/results/parallax.json and prints a table. Skips (exit 0) without ZInD.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from itertools import repeat
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from hal.world.manifest import Place, World, load_world
from hal.world.render import CameraModel, ViewRenderer
from hal.world.zind import import_zind, zind_dir, zind_tours

RESULTS = Path(__file__).resolve().parent / "results" / "parallax.json"
CONDITIONS = ("unmoved", "moved_0.5m", "moved_to_B")
STEP_M = 0.5


def _grey(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)


def ncc(a: np.ndarray, b: np.ndarray) -> float:
    """Normalised cross-correlation of two grey images after a sigma-2 blur (so the
    renderer's resampling softness does not dominate)."""
    fa = cv2.GaussianBlur(a.astype(np.float32), (0, 0), 2.0)
    fb = cv2.GaussianBlur(b.astype(np.float32), (0, 0), 2.0)
    fa -= fa.mean()
    fb -= fb.mean()
    den = math.sqrt(float((fa * fa).sum()) * float((fb * fb).sum()))
    return float((fa * fb).sum() / den) if den > 0 else 0.0


class Verifier:
    """Verified SIFT matches between two grey images."""

    def __init__(self) -> None:
        self.sift: cv2.SIFT = cv2.SIFT_create()  # type: ignore[attr-defined]
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)

    def features(self, grey: np.ndarray) -> tuple[Any, Any]:
        return self.sift.detectAndCompute(grey, None)

    def verified(self, fa: tuple[Any, Any], fb: tuple[Any, Any]) -> int:
        (ka, da), (kb, db) = fa, fb
        if da is None or db is None or len(ka) < 2 or len(kb) < 2:
            return 0
        good: dict[int, Any] = {}
        for p in self.matcher.knnMatch(da, db, k=2):
            if len(p) == 2 and p[0].distance < 0.75 * p[1].distance:
                m = p[0]
                # One match per keypoint of B: many-to-one matches onto the two keypoints
                # of a bare wall would all be "inliers" of a degenerate fundamental matrix.
                if m.trainIdx not in good or m.distance < good[m.trainIdx].distance:
                    good[m.trainIdx] = m
        if len(good) < 10:
            return 0
        pa = np.array([ka[m.queryIdx].pt for m in good.values()], dtype=np.float32)
        pb = np.array([kb[m.trainIdx].pt for m in good.values()], dtype=np.float32)
        _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 1.5, 0.999)
        n = int(mask.sum()) if mask is not None else 0
        return n if n >= 10 else 0


def pairs(world: World) -> list[tuple[Place, str, str]]:
    """Same-room panorama pairs (place, A, B) where the place has a layout."""
    out = []
    for place in world.places:
        if place.layout is None:
            continue
        for a, b in itertools.combinations([p.id for p in place.panoramas], 2):
            out.append((place, a, b))
    return out


class Views:
    """Grey views of one room and their SIFT features. A panorama's own view at a heading
    (a pair's target, or the unmoved condition) is made once for all the room's pairs."""

    def __init__(self, renderer: ViewRenderer, verifier: Verifier, place: Place) -> None:
        self.renderer, self.verifier, self.place = renderer, verifier, place
        self._own: dict[tuple[str, float], tuple[np.ndarray, tuple[Any, Any]]] = {}

    def own(self, pano_id: str, heading: float) -> tuple[np.ndarray, tuple[Any, Any]]:
        """The view of panorama `pano_id` from its own centre."""
        if (pano_id, heading) not in self._own:
            p = self.place.panorama(pano_id)
            self._own[(pano_id, heading)] = self.at(pano_id, p.x_m, p.y_m, heading)
        return self._own[(pano_id, heading)]

    def at(
        self, pano_id: str, x: float, y: float, heading: float
    ) -> tuple[np.ndarray, tuple[Any, Any]]:
        """The view rendered from panorama `pano_id` at world (x, y)."""
        img = self.renderer.render(self.place.id, x, y, heading, pano_id=pano_id).image
        grey = _grey(img)
        return grey, self.verifier.features(grey)


def measure_pair(views: Views, a_id: str, b_id: str, headings: list[float]) -> dict[str, Any]:
    """Per-condition mean NCC and total verified matches against B's real views."""
    a, b = views.place.panorama(a_id), views.place.panorama(b_id)
    dist = math.hypot(b.x_m - a.x_m, b.y_m - a.y_m)
    ux, uy = (b.x_m - a.x_m) / dist, (b.y_m - a.y_m) / dist
    step = min(STEP_M, dist)
    moved = {
        "moved_0.5m": (a.x_m + step * ux, a.y_m + step * uy),
        "moved_to_B": (b.x_m, b.y_m),
    }
    nccs: dict[str, list[float]] = {c: [] for c in CONDITIONS}
    matches = dict.fromkeys(CONDITIONS, 0)
    for h in headings:
        target, ft = views.own(b.id, h)
        seen = {"unmoved": views.own(a.id, h)}
        seen.update({c: views.at(a.id, x, y, h) for c, (x, y) in moved.items()})
        for cond in CONDITIONS:
            view, fv = seen[cond]
            nccs[cond].append(ncc(view, target))
            matches[cond] += views.verifier.verified(fv, ft)
    return {
        "place": views.place.id,
        "a": a_id,
        "b": b_id,
        "distance_m": round(dist, 3),
        "ncc": {c: round(float(np.mean(v)), 4) for c, v in nccs.items()},
        "verified_matches": matches,
    }


def measure_room(
    world: World,
    camera: CameraModel,
    place_id: str,
    ab: list[tuple[str, str]],
    headings: list[float],
) -> list[dict[str, Any]]:
    """Every pair (A, B) of one room; a worker process's task."""
    views = Views(ViewRenderer(world, camera), Verifier(), world.place(place_id))
    return [measure_pair(views, a, b, headings) for a, b in ab]


def run(
    world: World,
    headings: list[float],
    camera: CameraModel,
    limit: int | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """The whole benchmark over `world`'s pairs (the first `limit` of them if given), rooms
    in `workers` processes."""
    todo = pairs(world)[:limit] if limit else pairs(world)
    rooms = list(dict.fromkeys(p.id for p, _, _ in todo))
    ab = [[(a, b) for p, a, b in todo if p.id == r] for r in rooms]
    t0 = time.perf_counter()
    args = (repeat(world), repeat(camera), rooms, ab, repeat(headings))
    if workers > 1:
        # spawn, not fork: a forked child inherits BLAS and OpenMP thread state unsafely
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=context) as pool:
            per_room = list(pool.map(measure_room, *args))
    else:
        per_room = list(map(measure_room, *args))
    rows = [row for room in per_room for row in room]
    totals = {c: sum(r["verified_matches"][c] for r in rows) for c in CONDITIONS}
    mean_ncc = (
        {c: round(float(np.mean([r["ncc"][c] for r in rows])), 4) for c in CONDITIONS}
        if rows
        else {}
    )
    better = {
        "ncc": sum(r["ncc"]["moved_0.5m"] > r["ncc"]["unmoved"] for r in rows),
        "verified_matches": sum(
            r["verified_matches"]["moved_0.5m"] > r["verified_matches"]["unmoved"] for r in rows
        ),
    }
    return {
        "world": world.name,
        "pairs": len(rows),
        "headings_deg": headings,
        "camera": {"width": camera.width, "height": camera.height, "hfov_deg": camera.hfov_deg},
        "step_m": STEP_M,
        "mean_ncc": mean_ncc,
        "total_verified_matches": totals,
        "pairs_where_moved_0.5m_beats_unmoved": better,
        "seconds": round(time.perf_counter() - t0, 1),
        "rows": rows,
    }


def _table(res: dict[str, Any]) -> str:
    lines = [
        f"parallax benchmark: {res['pairs']} same-room pairs of {res['world']}, "
        f"{len(res['headings_deg'])} headings each"
    ]
    lines.append(f"{'condition':<12} {'mean NCC':>9} {'verified SIFT':>14}")
    for c in CONDITIONS:
        lines.append(
            f"{c:<12} {res['mean_ncc'].get(c, 0):>9.4f} {res['total_verified_matches'][c]:>14d}"
        )
    b = res["pairs_where_moved_0.5m_beats_unmoved"]
    lines.append(
        f"moved 0.5 m beats unmoved in {b['ncc']}/{res['pairs']} pairs by NCC, "
        f"{b['verified_matches']}/{res['pairs']} by verified matches ({res['seconds']} s)"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.parallax", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "--zind",
        type=Path,
        default=None,
        help="ZInD tour folder, or a folder of tours (the first is measured; default:"
        " $PLACEREC_ZIND or ../shared/data/zind)",
    )
    parser.add_argument(
        "--world", default=None, help="measure another world instead (a folder, or demo)"
    )
    parser.add_argument("--step-deg", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    headings = [float(h) for h in np.arange(0.0, 360.0, args.step_deg)]
    if args.world:
        res = run(load_world(args.world), headings, CameraModel(), workers=os.cpu_count() or 1)
    else:
        zdir = args.zind or zind_dir()
        tours = zind_tours(zdir)
        if not tours:
            print(f"parallax benchmark skipped: no ZInD at {zdir} (set PLACEREC_ZIND)")
            return 0
        with tempfile.TemporaryDirectory() as tmp:
            import_zind(tours[0], tmp)
            res = run(load_world(tmp), headings, CameraModel(), workers=os.cpu_count() or 1)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=1) + "\n")
    print(_table(res))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
