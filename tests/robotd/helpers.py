"""Test helpers: an in-process robotd (the real Daemon, settings, job store and offload
client) on the sim base, driven by its injectable one-iteration loop."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

from robotd.control import EventBus
from robotd.daemon import Daemon
from robotd.jobs import JobStore
from robotd.settings import Settings, load_settings
from robotd.stack import Stack


def settings_for(stack: Stack, name: str, endpoint: str, **sections: dict[str, Any]) -> Settings:
    cfg = stack.robotd_config(name, "sim://", "sim://?robot=sim", endpoint, **sections)
    return load_settings(cfg)


def sim_url(
    world: Any,
    place_id: str,
    pano_id: str,
    heading_deg: float,
    dx: float = 0.0,
    dy: float = 0.0,
    robot: str = "sim",
    speed: float = 8.0,
) -> str:
    """A sim:// base URL at a panorama's spot (plus an offset), metres from the reference."""
    place = world.place(place_id)
    ref, pano = place.panoramas[0], place.panorama(pano_id)
    x, y = pano.x_m - ref.x_m + dx, pano.y_m - ref.y_m + dy
    return (
        f"sim://?world=demo&place={place_id}&x={x:.3f}&y={y:.3f}&heading={heading_deg:.1f}"
        f"&speed={speed}&robot={robot}&seed={random.randrange(10_000)}"
    )


class InProcess:
    """A Daemon whose base can be put down anywhere (a new SimBase per `put_down`)."""

    def __init__(self, s: Settings, url: str) -> None:
        from hal.base import open_base
        from hal.camera import open_camera
        from robotd.main import make_link

        self.url = url
        self.store = JobStore(Path(s.jobs_db))
        self.bus = EventBus()
        self.daemon = Daemon(
            s,
            self.store,
            self.bus,
            lambda: open_base(self.url),
            open_camera(s.camera.url),
            lambda: make_link(s),
        )
        self.daemon.start()

    def put_down(self, url: str) -> None:
        self.url = url
        self.daemon.reopen_base()

    def run(self, kind: str, **params: Any) -> Any:
        job = self.store.enqueue(kind, params)
        assert self.daemon.run_once()
        return self.store.get(job.id)

    def close(self) -> None:
        self.daemon.close()
        self.store.close()


def teach_in_process(
    stack: Stack, endpoint: str, world: Any, visits: tuple[str, ...], rng: random.Random
) -> None:
    """Learn sweeps of `visits` of every place, through the Daemon on the sim base."""
    s = settings_for(stack, "teacher", endpoint, sweep={"settle_s": 0.0})
    first = world.places[0]
    rp = InProcess(s, sim_url(world, first.id, first.panoramas[0].id, 0.0))
    try:
        for place in world.places:
            for pano in place.panoramas:
                if pano.id not in visits:
                    continue
                rp.put_down(sim_url(world, place.id, pano.id, rng.uniform(0, 360)))
                job = rp.run("learn", place=place.id, visit=pano.id)
                assert "succeeded" == job.state, job.error
    finally:
        rp.close()
