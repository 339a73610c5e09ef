"""An in-process robotd on the sim base: the real Daemon, settings, job store and offload
client, driven one job at a time by its one-iteration loop (no control socket, no threads
of ours). The tests and `bench.robot_sweeps` put the sim robot down anywhere in a world
with it and run learn and localise jobs as robotd would."""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

from robotd.control import EventBus
from robotd.daemon import Daemon
from robotd.errors import JobError
from robotd.jobs import Job, JobStore
from robotd.settings import Settings, load_settings
from robotd.stack import Stack


def settings_for(stack: Stack, name: str, endpoint: str, **sections: dict[str, Any]) -> Settings:
    """robotd's settings for the sim base and camera and the worker at `endpoint`."""
    # insecure given (its default) so that no section can be taken for it
    cfg = stack.robotd_config(
        name, "sim://", "sim://?robot=sim", endpoint, insecure=False, **sections
    )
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
    seed: int | None = None,
) -> str:
    """A sim:// base URL at a panorama's spot (plus an offset in metres), true start heading
    `heading_deg`; `seed` the base's turn errors (random unless given)."""
    place = world.place(place_id)
    ref, pano = place.panoramas[0], place.panorama(pano_id)
    x, y = pano.x_m - ref.x_m + dx, pano.y_m - ref.y_m + dy
    seed = random.randrange(10_000) if seed is None else seed
    return (
        f"sim://?world={world.name}&place={place_id}&x={x:.3f}&y={y:.3f}"
        f"&heading={heading_deg:.1f}&speed={speed}&robot={robot}&seed={seed}"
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

    def put_down(self, url: str, camera_seed: int | None = None) -> None:
        """The robot at the sim base `url`; with `camera_seed`, the sim camera's noise
        from here on drawn from it (`SimCamera.reseed`), not from the run's one stream."""
        self.url = url
        self.daemon.reopen_base()
        if camera_seed is not None:
            from hal.camera.sim import SimCamera

            camera = self.daemon.camera
            if not isinstance(camera, SimCamera):
                raise TypeError(f"{camera.url}: only the sim camera can be reseeded")
            camera.reseed(camera_seed)

    def true_heading_deg(self) -> float:
        """Where the sim robot truly faces now (deg, world frame), not its odometry."""
        from hal.base.sim import SimBase

        base = self.daemon.base
        if not isinstance(base, SimBase):
            raise TypeError(f"{self.url}: only the sim base knows its true pose")
        return base.true_pose().heading_deg

    def run(self, kind: str, **params: Any) -> Job:
        """Enqueue one job and run it to its end; returns the job as stored."""
        job = self.store.enqueue(kind, params)
        if not self.daemon.run_once():
            raise JobError(f"job {job.id} ({kind}) was not run")
        return self.store.get(job.id)

    def close(self) -> None:
        self.daemon.close()
        self.store.close()


def teach_in_process(
    stack: Stack,
    endpoint: str,
    world: Any,
    visits: tuple[str, ...],
    rng: random.Random,
    places: list[str] | None = None,
) -> dict[tuple[str, str], float]:
    """Learn sweeps of `visits` of every place (or of `places`), through the Daemon on the
    sim base, each from a random true heading (its turn errors seeded from `rng` too).
    Returns each learn's true start heading (deg; its stored frame's 0) per (place, visit).
    Raises JobError naming a learn that failed."""
    s = settings_for(stack, "teacher", endpoint, sweep={"settle_s": 0.0})
    first = world.places[0]
    rp = InProcess(s, sim_url(world, first.id, first.panoramas[0].id, 0.0))
    starts: dict[tuple[str, str], float] = {}
    try:
        for place in world.places:
            if places is not None and place.id not in places:
                continue
            for pano in place.panoramas:
                if pano.id not in visits:
                    continue
                start = rng.uniform(0, 360)
                seed = rng.randrange(10_000)
                # the base's turn errors and the camera's noise from the learn's own seed
                rp.put_down(sim_url(world, place.id, pano.id, start, seed=seed), seed)
                job = rp.run("learn", place=place.id, visit=pano.id)
                if job.state != "succeeded":
                    raise JobError(f"learn of {place.id}/{pano.id} {job.state}: {job.error}")
                starts[(place.id, pano.id)] = round(start, 1)
    finally:
        rp.close()
    return starts
