"""`offload db camera`: the camera's field of view measured from every stored visit's turn
(vision.camera), beside what each visit stored and what a worker reads the sweeps at."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vision.config import SPEC_HELP


def add_parser(dsub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    cam = dsub.add_parser(
        "camera", help="measure the camera's field of view from every stored visit's turn"
    )
    cam.add_argument("--db", type=Path, required=True)
    cam.add_argument("--config", default="default", help=SPEC_HELP)
    cam.add_argument("--json", action="store_true")
    cam.set_defaults(func=_camera)


def _camera(args: argparse.Namespace) -> int:
    import statistics
    from itertools import groupby

    from vision.camera import camera_differs, estimate_hfov, stored_choice
    from vision.config import preset
    from vision.database import KeypointDB

    assumed = preset(args.config).votes.hfov_deg
    rows = []
    with KeypointDB(args.db, create=False, read_only=True) as db:
        stored = {(p, v): h for p, v, h, _ in db.cameras()}
        for (place, visit), sets in groupby(db.sets(), key=lambda r: (r.place, r.visit)):
            est = estimate_hfov(sorted(sets, key=lambda r: r.heading_deg), assumed)
            rows.append(
                {
                    "place": place,
                    "visit": visit,
                    "hfov_deg": None if est is None else est.hfov_deg,
                    "steps": None if est is None else est.steps,
                    "closed": None if est is None else est.closed,
                    # what the visit measured when it was written: what a worker reads
                    "stored_hfov_deg": stored.get((place, visit)),
                }
            )
        # what a worker not told its camera reads the sweeps at (offload.worker): the
        # estimates stored with the visits, not these measured afresh
        choice = stored_choice(db, assumed)
    found = [r["hfov_deg"] for r in rows if r["hfov_deg"] is not None]
    median = statistics.median(found) if found else None
    unstored = [r for r in rows if r["hfov_deg"] is not None and r["stored_hfov_deg"] is None]
    if args.json:
        json.dump(
            {
                "assumed_deg": assumed,
                "median_deg": median,
                "worker_reads_at_deg": choice.hfov_deg,
                "closed_agree": choice.agree,
                "visits_without_stored_estimate": len(unstored),
                "visits": rows,
            },
            sys.stdout,
        )
        print()
        return 0
    for r in rows:
        got = (
            "too few steps measured"
            if r["hfov_deg"] is None
            else (
                f"{r['hfov_deg']:.1f} deg from {r['steps']} steps"
                + (", the circle closed" if r["closed"] else "")
            )
        )
        if r["stored_hfov_deg"] is not None:
            got += f"; stored with the visit {r['stored_hfov_deg']:.1f}"
        elif r["hfov_deg"] is not None:
            got += " (none stored with the visit)"
        print(f"{r['place']}/{r['visit']}: {got}")
    if unstored:
        print(
            f"{len(unstored)} visits hold no estimate of their own (written before the"
            " database stored them): a worker does not count them; `offload db reextract`"
            " stores them"
        )
    if median is None:
        print("no visit measured the field of view")
        return 0
    print(f"median {median:.1f} deg over {len(found)} visits; {args.config} assumes {assumed:.1f}")
    if choice.adopted:
        print(
            f"a worker served with --config {args.config} reads the sweeps at "
            f"{choice.hfov_deg:.1f} deg: its {choice.closed} closed sweeps agree on it"
        )
    elif not choice.agree:
        print(
            f"the closed sweeps disagree (different cameras?): a worker reads them at "
            f"{assumed:.1f} unless served with --config {args.config}+votes.hfov_deg=N"
        )
    elif camera_differs(median, assumed):
        print(
            f"the camera differs: serve with --config {args.config}+votes.hfov_deg={median:.1f}"
            " (no sweep closed its circle, so the worker does not choose it itself)"
        )
    return 0
