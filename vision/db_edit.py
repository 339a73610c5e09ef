"""Editing what a keypoint database holds, by name: places put in an area or taken out of
theirs, visits and whole places removed."""

from __future__ import annotations

from collections.abc import Sequence

from robotd.errors import DatabaseError
from robotd.words import listed
from vision.db_read import ReadDB
from vision.names import AREA_RULE, is_area_name


class EditDB(ReadDB):
    """A keypoint database's places, visits and areas edited, each edit one transaction."""

    def set_area(self, area: str | None, places: Sequence[str]) -> dict[str, str]:
        """Put `places` in `area` (None: in none), all or none of them: a place not in
        the database is refused by name. Returns the areas after."""
        with self._tx():
            self._set_area(area, places)
        return self.areas()

    def _set_area(self, area: str | None, places: Sequence[str]) -> None:
        if area is not None and not area.strip():
            raise DatabaseError("an area needs a name (or none, to take places out of theirs)")
        if area is not None and not is_area_name(area):
            # an area's name is shown in robotctl's line a frame and a dataset's JSON
            raise DatabaseError(f"bad area name {area!r}: {AREA_RULE}")
        c = self._conn
        known = {r[0] for r in c.execute("SELECT name FROM places")}
        unknown = sorted(set(places) - known)
        if unknown:
            raise DatabaseError(
                f"no place {', '.join(map(repr, unknown))} in {self.path}: teach it first"
                f" (it holds {listed(sorted(known), 10) or 'no place yet'})"
            )
        c.executemany("UPDATE places SET area=? WHERE name=?", [(area, p) for p in places])

    def remove(self, names: Sequence[str]) -> list[tuple[str, str]]:
        """Remove visits ("place/visit") and whole places ("place") in one transaction,
        with their sets, frames and measured headings; a name the database lacks is
        refused by name and nothing is removed. A place left without visits goes too (and
        with it its area). Returns the (place, visit) pairs removed."""
        stored = self.visits()
        gone: list[tuple[str, str]] = []
        unknown = []
        for name in names:
            place, _, visit = name.partition("/")
            hit = [k for k in stored if k[0] == place and (not visit or k[1] == visit)]
            if not hit:
                unknown.append(name)
            gone.extend(k for k in hit if k not in gone)
        if unknown:
            raise DatabaseError(
                f"no {' or '.join(map(repr, unknown))} in {self.path} (name a place, or a"
                f" visit as place/visit: `offload db stats --db {self.path}` lists them)"
            )
        with self._tx():
            c = self._conn
            for place, visit in gone:
                c.execute(
                    "DELETE FROM visits WHERE name=? AND place_id=(SELECT id FROM places"
                    " WHERE name=?)",
                    (visit, place),
                )
            c.execute("DELETE FROM places WHERE id NOT IN (SELECT place_id FROM visits)")
        return gone
