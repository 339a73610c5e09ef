"""The order in which a sweep takes its headings.

One step at a time (the thesis's sweep), or coarse first: a localise sweep that looks round
in steps of `coarse_deg` first sees, after a few frames, the parts of the room a sweep one
step at a time reaches only after many; its later laps fill in between. Neighbouring
frames 10 deg apart share 80 % of a 48.8 deg view, so the first frames of a one-step sweep
add little the one before did not see, where a place is told apart by how wide a view its
matches span (`cautious`'s rule, and `default`'s in a close race).
"""

from __future__ import annotations

from robotd.errors import ConfigError


def sweep_order(frames: int, step_deg: float, coarse_deg: float = 0.0) -> list[int]:
    """The step numbers (frame n points n * step_deg from the start) in the order the sweep
    takes them: 0, 1, 2, ... where `coarse_deg` is 0, else every k-th step round (k =
    coarse_deg / step_deg), then the next lap one step on: for 36 steps of 10 deg at 30,
    0, 3, 6, ... 33, 1, 4, ... 34, 2, 5, ... 35."""
    if not coarse_deg:
        return list(range(frames))
    k = round(coarse_deg / step_deg)
    if k < 1 or abs(k * step_deg - coarse_deg) > 1e-6:
        raise ConfigError(
            f"coarse_deg {coarse_deg:g} is not a multiple of the sweep's step {step_deg:g} deg"
        )
    return [n for lap in range(k) for n in range(lap, frames, k)]
