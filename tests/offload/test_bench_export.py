"""A lab's own places end to end: taught through a real worker (ZeroMQ on loopback), with
a robot's odometry headings and visit names, `offload db export`ed, benched without
truth.json, imported and exported again."""

from __future__ import annotations

import json
import random
from pathlib import Path

import cv2
import pytest

from hal.world.equirect import render_view
from offload.cli import main as offload
from offload.codec import decode, encode, encode_image, pack
from offload.protocol import End, Frame
from tests.offload.conftest import PANOS, dealer, request, thread_worker

W, H = 160, 120  # small frames: quick to teach, extract and bench
# a robot's visits, named by when they were taught
VISITS = {"kitchen": ("20261217T0930", "20261218T1015"), "office": ("20261217T0945",)}


def _learn(sock: object, place: str, visit: str, pano: str, turn_deg: float) -> None:
    """One learn sweep of 36 frames at odometry headings up to 2 deg off the nominal ones."""
    image = cv2.imread(str(PANOS / f"{pano}.jpg"))
    rng = random.Random(f"{place}/{visit}")
    sweep = f"learn-{place}-{visit}"
    for seq, nominal in enumerate(range(0, 360, 10)):
        h = nominal + rng.uniform(-2.0, 2.0)
        jpeg = encode_image(render_view(image, h + turn_deg, W, H), "jpeg")
        frame = Frame(
            sweep_id=sweep,
            seq=seq,
            mode="learn",
            heading_deg=h,
            width=W,
            height=H,
            nbytes=len(jpeg),
            place=place,
            visit=visit,
        )
        assert request(sock, encode(frame, jpeg), timeout_s=30) is not None  # type: ignore[arg-type]
    reply = request(sock, [pack(End(sweep_id=sweep, frame_count=36))], timeout_s=60)  # type: ignore[arg-type]
    final = decode(reply or [])[0]
    assert (place, visit) == (final.visit["place"], final.visit["visit"])


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The database a worker wrote from three learn sweeps, exported as a dataset."""
    root = tmp_path_factory.mktemp("lab")
    with thread_worker(root / "places.sqlite") as ep, dealer(ep) as sock:
        for place, visits in VISITS.items():
            for k, visit in enumerate(visits):
                _learn(sock, place, visit, f"{place}_{'AB'[k]}", 17.0 * k)
    out = root / "mine"
    assert 0 == offload(["db", "export", "--db", str(root / "places.sqlite"), "--out", str(out)])
    return out


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_export_import_export_gives_the_same_files(exported, tmp_path):
    """What export writes, import reads back whole: exported again, every frame file is
    byte for byte the same, and dataset.json too but for the file it names as its source."""
    db, again = tmp_path / "again.sqlite", tmp_path / "again"
    assert 0 == offload(["db", "import", str(exported), "--db", str(db)])
    assert 0 == offload(["db", "export", "--db", str(db), "--out", str(again)])
    first, second = _files(exported), _files(again)
    meta = [json.loads(files.pop("dataset.json")) for files in (first, second)]
    for m in meta:
        m.pop("source")
    assert (first, meta[0]) == (second, meta[1])
    assert {"kitchen/20261217T0930/000.jpg", "office/20261217T0945/350.jpg"} <= first.keys()


def test_an_export_is_benched_without_truth(exported, capsys):
    """An exported dataset has no truth.json: the benchmark asks each taught-twice place's
    visits, its heading errors and distances null, the table a '-' for them."""
    from vision.bench import run_benchmark

    run = run_benchmark(exported, ("thesis",), ("loo",), (True,))["configs"][0]["runs"][0]
    got = [
        (q["place"], q["visit"], q["heading_error_deg"], q["nearest_own_m"]) for q in run["queries"]
    ]
    assert [("kitchen", v, None, None) for v in VISITS["kitchen"]] == got
    assert (None, None) == (
        run["summary"]["heading_error_median_deg"],
        run["summary"]["wrong_answer_taught_nearer"],
    )


def test_an_exports_table_leaves_out_the_columns_it_has_no_values_for(
    exported, capsys, monkeypatch
):
    """A robot's own export has no truth.json nor areas: the table leaves out the six
    columns that would be "-" in every row (nearest taught, taught nearer, both headings,
    both areas), so it is 12 columns, not 18, and keeps the times."""
    from vision.bench_table import HEADER

    monkeypatch.setenv("COLUMNS", "400")  # each header on one line
    assert 0 == offload(["bench", str(exported), "--config", "thesis", "--db", "pruned"])
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("┃"))
    gone = [HEADER[i] for i in (4, 5, 11, 12, 13, 14)]
    assert [h for h in HEADER if h not in gone] == [c.strip() for c in line.strip("┃").split("┃")]


def test_a_place_taught_once_is_said_not_asked(exported):
    """loo asks only places taught twice: the one taught once is named in a status line,
    not left out of the table's count without a word."""
    from vision.bench import run_benchmark

    said: list[str] = []
    run_benchmark(exported, ("thesis",), ("loo",), (True,), status=said.append)
    want = (
        "loo: office taught once, so not asked (leave-one-visit-out needs two visits of a"
        " place: teach each again from another spot)"
    )
    assert [want] == [line for line in said if line.startswith("loo:")]
