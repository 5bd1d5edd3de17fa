"""The feedback store on SQLite and on a real PostgreSQL server: a record is there whole or not at all,
images once by sha256, bad input and a store that is down refused before anything is written, and every
acknowledged record kept through a kill -9 of the process writing them."""

from __future__ import annotations

import hashlib
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import pytest
from feedback_helpers import PostgresServer, jpeg, row_counts

from roboeye.answers import Verdict
from roboeye.errors import InvalidInputError, NotFoundError, UnavailableError
from roboeye.feedback import AnswerSeen, Feedback, open_store, record_feedback

REPO = Path(__file__).resolve().parents[2]


def _feedback(views: tuple[bytes, ...], **changes) -> Feedback:
    answer = AnswerSeen("v1", ("obj1", "obj2"), Verdict.IDENTIFIED, 0.995)
    answer = replace(answer, **{k: changes.pop(k) for k in list(changes) if k in AnswerSeen.__annotations__})
    return replace(Feedback(views, answer, "obj2", False, "station-1"), **changes)


def test_a_record_reads_back_whole_and_images_are_stored_once(store_dsn):
    store = open_store(store_dsn)
    a, b = jpeg(1), jpeg(2)
    _, first = record_feedback(store, _feedback((a, b)))
    _, second = record_feedback(store, _feedback((b,), true_item_id="new-1", new_item=True, confidence=None))
    assert first.created and second.created and second.record_id > first.record_id
    records = store.records()
    assert [r.record_id for r in records] == [first.record_id, second.record_id]
    one, two = records
    assert one.answer == AnswerSeen("v1", ("obj1", "obj2"), Verdict.IDENTIFIED, 0.995)
    assert (one.true_item_id, one.new_item, one.station_id) == ("obj2", False, "station-1")
    assert (two.true_item_id, two.new_item, two.answer.confidence) == ("new-1", True, None)
    assert [v.sha256 for v in one.views] == [hashlib.sha256(a).hexdigest(), hashlib.sha256(b).hexdigest()]
    assert [v.file_name for v in two.views] == [f"{hashlib.sha256(b).hexdigest()}.jpg"]
    assert store.image(one.views[1].sha256) == b
    # b is in both records and stored once
    assert row_counts(store_dsn) == {"feedback_images": 2, "feedback_records": 2, "feedback_views": 3}
    store.close()


def test_a_retried_request_id_is_written_once(store_dsn):
    store = open_store(store_dsn)
    feedback = _feedback((jpeg(1),), request_id="station-1:42")
    _, first = record_feedback(store, feedback)
    _, again = record_feedback(store, feedback)
    assert first.created and not again.created and again.record_id == first.record_id
    assert row_counts(store_dsn) == {"feedback_images": 1, "feedback_records": 1, "feedback_views": 1}


def test_since_keeps_the_later_records(store_dsn):
    store = open_store(store_dsn)
    record_feedback(store, _feedback((jpeg(1),)))
    time.sleep(0.01)
    middle = time.time()
    _, later = record_feedback(store, _feedback((jpeg(2),)))
    assert [r.record_id for r in store.records(since=middle)] == [later.record_id]
    assert len(store.records()) == 2


BAD = [
    ({"views": (b"\xff" * (8 * 1024 * 1024 + 1),)}, "view 1 is 8388609 bytes, at most 8388608 allowed"),
    ({"views": ()}, "no views"),
    ({"views": (jpeg(1),) * 4}, "got 4 views, at most 3 allowed"),
    ({"views": (jpeg(1), b"GIF89a not ours")}, "view 2 is not a JPEG, PNG or WebP image"),
    ({"true_item_id": "../../etc/passwd"}, "true_item_id '../../etc/passwd' contains a path character"),
    ({"true_item_id": "shelf/obj2"}, "contains a path character"),
    ({"true_item_id": ""}, "true_item_id is empty"),
    ({"true_item_id": "x" * 257}, "true_item_id has 257 characters, at most 256"),
    ({"true_item_id": "   "}, "true_item_id '   ' begins or ends with whitespace"),
    ({"true_item_id": "obj2 "}, "true_item_id 'obj2 ' begins or ends with whitespace"),
    ({"true_item_id": "\u00a0obj2"}, "begins or ends with whitespace"),
    ({"station_id": "st\\1"}, "contains a path character"),
    ({"station_id": "st\n1"}, "station_id"),
    ({"request_id": "a/b"}, "request_id"),
    ({"item_ids": ("obj1", "../obj2")}, "answered item 2"),
    ({"catalog_version": "../v1"}, "catalog_version '../v1' is not a version name"),
    ({"confidence": 1.5}, "confidence is 1.5"),
]


@pytest.mark.parametrize("change, message", BAD, ids=[m[:28] for _, m in BAD])
def test_bad_input_is_refused_before_anything_is_written(store_dsn, change, message):
    store = open_store(store_dsn)
    good = _feedback((jpeg(7),))
    record_feedback(store, good)
    before = row_counts(store_dsn)
    with pytest.raises(InvalidInputError, match=re.escape(message)):
        record_feedback(store, _feedback(**{"views": good.views, **change}))
    assert row_counts(store_dsn) == before


@dataclass
class Catalog:
    """A KnownCatalog of two versions and three items."""

    served_version: str = "v2"
    versions: set[str] = field(default_factory=lambda: {"v1", "v2"})
    items: set[str] = field(default_factory=lambda: {"obj1", "obj2", "obj3"})

    def has_version(self, version: str) -> bool:
        return version in self.versions

    def has_item(self, item_id: str) -> bool:
        return item_id in self.items


def test_the_catalog_checks_version_and_true_item(tmp_path):
    dsn = f"sqlite:///{tmp_path / 'feedback.db'}"
    store = open_store(dsn)
    views = (jpeg(1),)
    with pytest.raises(NotFoundError, match="catalog version 'v9' is not under"):
        record_feedback(store, _feedback(views, catalog_version="v9"), Catalog())
    with pytest.raises(InvalidInputError, match="true item 'obj9' is not in catalog v2: record it as a new"):
        record_feedback(store, _feedback(views, true_item_id="obj9"), Catalog())
    assert row_counts(dsn)["feedback_records"] == 0
    recorded, _ = record_feedback(store, _feedback(views, catalog_version=""), Catalog())
    assert recorded.answer.catalog_version == "v2"  # empty: the served version
    record_feedback(store, _feedback(views, true_item_id="obj9", new_item=True), Catalog())
    assert [r.answer.catalog_version for r in store.records()] == ["v2", "v1"]
    with pytest.raises(InvalidInputError, match="catalog_version is empty"):  # nothing to fill it from
        record_feedback(store, _feedback(views, catalog_version=""))


@pytest.mark.parametrize(
    "dsn, message",
    [
        ("sqlite:///{tmp}/no-such-folder/feedback.db", "cannot be opened"),
        (
            "postgresql://roboeye@/feedback?host={tmp}/no-such-socket&connect_timeout=2",
            "postgresql feedback store",
        ),
    ],
)
def test_a_store_that_is_down_is_unavailable(tmp_path, dsn, message):
    if dsn.startswith("postgresql"):
        pytest.importorskip("psycopg")
    store = open_store(dsn.format(tmp=tmp_path))
    with pytest.raises(UnavailableError, match=message):
        record_feedback(store, _feedback((jpeg(1),)))


def test_a_restarted_postgresql_server_is_reconnected():
    server = PostgresServer()  # its own: this test stops it
    try:
        dsn = server.new_database("restarts")
        store = open_store(dsn)
        record_feedback(store, _feedback((jpeg(1),)))
        server.stop()
        with pytest.raises(UnavailableError):
            record_feedback(store, _feedback((jpeg(2),)))
        server.start()
        record_feedback(store, _feedback((jpeg(3),)))
        assert row_counts(dsn)["feedback_records"] == 2  # the refused one is not there
        store.close()
    finally:
        server.remove()


def test_a_postgresql_lock_held_elsewhere_is_unavailable_after_the_lock_timeout(postgres):
    """A replica stuck inside a transaction holding a request id (its connection cut, the server not yet
    aware) makes a retry of that request wait on the row: it is UNAVAILABLE after the lock timeout, not
    a thread blocked (with the store's lock, so every other record behind it) until the server gives up."""
    import threading

    import psycopg

    from roboeye.feedback.store import PostgresFeedbackStore

    dsn = postgres.new_database("stuck")
    store = PostgresFeedbackStore(dsn, lock_timeout=1.0)
    record_feedback(store, _feedback((jpeg(1),)))  # the tables exist
    stuck = psycopg.connect(dsn)
    stuck.execute(
        "INSERT INTO feedback_records (request_id, recorded_at, station_id, catalog_version, "
        "answered_item_ids, verdict, true_item_id, new_item, view_count) "
        "VALUES ('r1', 0, 's', 'v1', '[]', 'identified', 'obj2', false, 0)"
    )
    outcome: list[object] = []

    def retry() -> None:
        try:
            outcome.append(record_feedback(store, _feedback((jpeg(2),), request_id="r1")))
        except UnavailableError as exc:
            outcome.append(exc)

    caller = threading.Thread(target=retry)
    caller.start()
    caller.join(10)
    stuck.rollback()  # lets a caller that is still waiting go on
    caller.join()
    stuck.close()
    assert len(outcome) == 1 and isinstance(outcome[0], UnavailableError), outcome
    assert "lock timeout" in str(outcome[0])
    _, receipt = record_feedback(store, _feedback((jpeg(3),), request_id="r1"))  # the next call goes on
    assert receipt.created
    store.close()


def test_unknown_store_kinds_are_refused():
    for dsn, message in (
        ("mysql://x", "unknown feedback store 'mysql'"),
        ("sqlite://relative.db", "sqlite:///PATH"),
        ("/var/lib/feedback.db", "unknown feedback store"),
    ):
        with pytest.raises(InvalidInputError, match=message):
            open_store(dsn)


WRITER = """
import sys
sys.path.insert(0, "tests/feedback")
from feedback_helpers import jpeg
from roboeye.answers import Verdict
from roboeye.feedback import AnswerSeen, Feedback, open_store, record_feedback

store = open_store(sys.argv[1])
burst = int(sys.argv[2])
answer = AnswerSeen("v1", ("obj1", "obj2"), Verdict.IDENTIFIED, 0.9)
for i in range(burst * 10**5, (burst + 1) * 10**5):
    # three views of 256 px, the first shared with the record before: a transaction writes up to 3 images
    views = (jpeg(i, 256), jpeg(i + 1, 256), jpeg(10**7 + i, 256))
    _, receipt = record_feedback(store, Feedback(views, answer, "obj2", False, "burst", f"burst-{i}"))
    print(receipt.record_id, flush=True)  # acknowledged: committed
"""


def _burst_then_kill(dsn: str, burst: int, acknowledged_before_kill: int, delay: float) -> list[int]:
    """Run a writer, kill -9 it ``delay`` seconds after its ``acknowledged_before_kill``-th record; returns
    the ids of every record it acknowledged."""
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, dsn, str(burst)], cwd=REPO, stdout=subprocess.PIPE, text=True
    )
    assert writer.stdout is not None
    acknowledged = []
    for line in writer.stdout:
        acknowledged.append(int(line))
        if len(acknowledged) == acknowledged_before_kill:
            break
    time.sleep(delay)  # somewhere inside a later record's transaction, most likely
    writer.send_signal(signal.SIGKILL)
    acknowledged += [int(line) for line in writer.stdout]  # printed before the kill: acknowledged too
    assert writer.wait() == -signal.SIGKILL
    return acknowledged


def test_every_acknowledged_record_survives_a_kill_9_of_its_writer(store_dsn):
    open_store(store_dsn).records()  # the tables exist before the bursts
    acknowledged = []
    for burst, delay in enumerate((0.004, 0.011, 0.019)):  # three kills, at three points of a record
        acknowledged += _burst_then_kill(store_dsn, burst, 12, delay)
    store = open_store(store_dsn)
    records = store.records()  # raises if a record lacks any of its views
    ids = [r.record_id for r in records]
    assert set(acknowledged) <= set(ids)
    assert len(ids) - len(acknowledged) <= 3  # at most the one each writer committed as it was killed
    counts = row_counts(store_dsn)
    assert counts["feedback_views"] == 3 * counts["feedback_records"]
    for record in records:
        for view in record.views:
            assert hashlib.sha256(store.image(view.sha256)).hexdigest() == view.sha256
    # the killed writers left no lock or open transaction behind: the store takes new records
    _, receipt = record_feedback(store, _feedback((jpeg(5),)))
    assert receipt.record_id > max(ids)


def test_export_since_a_time_and_a_bad_time(tmp_path, capsys):
    import csv
    from datetime import UTC, datetime

    from roboeye_cli.main import main

    dsn = f"sqlite:///{tmp_path / 'feedback.db'}"
    store = open_store(dsn)
    record_feedback(store, _feedback((jpeg(1),), true_item_id="new-1", new_item=True))
    time.sleep(0.01)
    since = datetime.now(UTC).isoformat()
    record_feedback(store, _feedback((jpeg(2), jpeg(3))))
    out = tmp_path / "export"
    assert main(["feedback", "export", "--store", dsn, "--out", str(out), "--since", since]) == 0
    assert "1 records: 0 new-item views" in capsys.readouterr().out
    with open(out / "queries_feedback.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["query_id"], r["item_id"]) for r in rows] == [("feedback-2", "obj2")] * 2
    assert [(out / r["image"]).read_bytes() for r in rows] == [jpeg(2), jpeg(3)]
    assert (out / "catalog_additions.csv").read_text().strip() == "item_id,image"
    assert main(["feedback", "export", "--store", dsn, "--out", str(out), "--since", "yesterday"]) == 2
    assert "--since 'yesterday' is not an ISO 8601 date or time" in capsys.readouterr().err


def test_export_of_a_store_that_is_not_there_is_refused_and_makes_nothing(tmp_path, capsys):
    from roboeye_cli.main import main

    missing = tmp_path / "typo.db"
    out = tmp_path / "export"
    assert main(["feedback", "export", "--store", f"sqlite:///{missing}", "--out", str(out)]) == 2
    assert f"no feedback store at {missing}" in capsys.readouterr().err
    assert not missing.exists() and not out.exists()


def test_a_jpeg_with_more_pictures_is_exported_as_a_jpeg(tmp_path):
    """Phone and stereo cameras write JPEGs with further pictures after the first (an MP extension), which
    Pillow reads as MPO: the export names it .jpg, as any JPEG, and does not stop at it."""
    import io

    from PIL import Image

    from indexer.csv_files import read_catalog_csv
    from indexer.feedback_export import export_feedback

    image = Image.open(io.BytesIO(jpeg(1)))
    buffer = io.BytesIO()
    image.save(buffer, format="MPO", save_all=True, append_images=[image])
    mpo = buffer.getvalue()
    store = open_store(f"sqlite:///{tmp_path / 'feedback.db'}")
    record_feedback(store, _feedback((mpo,), true_item_id="new-1", new_item=True))
    export_feedback(store, tmp_path / "export")
    [row] = read_catalog_csv(tmp_path / "export" / "catalog_additions.csv")
    assert (row.item_id, row.image.name) == ("new-1", f"{hashlib.sha256(mpo).hexdigest()}.jpg")
    assert row.image.read_bytes() == mpo
