"""What robotd needs of its offload link (offload.client.OffloadClient), and its replies as
plain dicts."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, cast


class OffloadLink(Protocol):
    """What the executor needs of offload.client.OffloadClient."""

    cancelled: Callable[[], bool]  # asked while a call waits for the worker

    def start_sweep(
        self, sweep_id: str, mode: str, place: str | None = None, visit: str | None = None
    ) -> Any: ...

    def send_frame(
        self,
        sweep_id: str,
        seq: int,
        heading_deg: float,
        odometry: tuple[float, float, float] | None,
        jpeg_bytes: bytes,
        width: int,
        height: int,
        capture_time: float,
    ) -> Any: ...

    def decisions(self, timeout_s: float) -> Any: ...

    def decision_for(self, sweep_id: str, seq: int, timeout_s: float) -> Any: ...

    def end_sweep(self, sweep_id: str, timeout_s: float) -> Any: ...

    def resume(self, sweep_id: str) -> Any: ...

    # the sweep's reconnects and frames replayed since the last call (the job's record)
    def take_link_counts(self, sweep_id: str) -> dict[str, int]: ...

    # robotd's status reads it from the control thread: what waits for the worker now
    def waiting(self) -> dict[str, Any] | None: ...

    # The daemon's: give up a failed sweep, and drop a client before making a new one.
    def abandon(self, sweep_id: str) -> Any: ...

    def close(self) -> Any: ...


def as_dict(obj: Any) -> dict[str, Any]:
    """A decision (pydantic model or dict) as a plain dict."""
    if obj is None:
        return {}
    if isinstance(obj, dict):
        return obj
    return cast(dict[str, Any], obj.model_dump(mode="json"))
