"""Where feedback records live: one interface, SQLite (the embedded default) and PostgreSQL (shared).

``open_store(dsn)`` picks the implementation: ``sqlite:///PATH`` (a file under a data directory, WAL,
synchronous=FULL) or ``postgresql://...`` (psycopg 3; libpq reads a password from the DSN or
``PGPASSWORD``). Both keep the same three tables and run the same statements: a record, its views
and any image not stored before are written in one transaction, so a record is there whole or not at
all, and ``record`` returns only after the commit. A view's bytes are stored once, by sha256. A store
that cannot be reached raises UnavailableError; the next call tries again.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote, urlsplit

from roboeye.answers import Verdict
from roboeye.errors import InvalidInputError, NotFoundError, UnavailableError
from roboeye.feedback.records import IMAGE_EXTENSIONS, AnswerSeen, Feedback, Receipt

_SCHEMA = [
    """CREATE TABLE IF NOT EXISTS feedback_images (
        sha256 TEXT PRIMARY KEY,
        format TEXT NOT NULL,
        bytes INTEGER NOT NULL,
        data {blob} NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS feedback_records (
        id {id_column},
        request_id TEXT UNIQUE,
        recorded_at DOUBLE PRECISION NOT NULL,
        station_id TEXT NOT NULL,
        catalog_version TEXT NOT NULL,
        answered_item_ids TEXT NOT NULL,
        verdict TEXT NOT NULL,
        confidence DOUBLE PRECISION,
        true_item_id TEXT NOT NULL,
        new_item BOOLEAN NOT NULL,
        view_count INTEGER NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS feedback_views (
        record_id BIGINT NOT NULL REFERENCES feedback_records (id),
        position INTEGER NOT NULL,
        sha256 TEXT NOT NULL REFERENCES feedback_images (sha256),
        PRIMARY KEY (record_id, position))""",
    "CREATE INDEX IF NOT EXISTS feedback_records_recorded_at ON feedback_records (recorded_at)",
]
# Statements in sqlite3's qmark style; the PostgreSQL store turns each ? into psycopg's %s.
_INSERT_IMAGE = (
    "INSERT INTO feedback_images (sha256, format, bytes, data) VALUES (?, ?, ?, ?) "
    "ON CONFLICT (sha256) DO NOTHING"
)
_INSERT_RECORD = (
    "INSERT INTO feedback_records (request_id, recorded_at, station_id, catalog_version, answered_item_ids, "
    "verdict, confidence, true_item_id, new_item, view_count) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
    "ON CONFLICT (request_id) DO NOTHING RETURNING id"
)
_RECORD_OF_REQUEST = "SELECT id FROM feedback_records WHERE request_id = ?"
_INSERT_VIEW = "INSERT INTO feedback_views (record_id, position, sha256) VALUES (?, ?, ?)"
_SELECT_RECORDS = (
    "SELECT id, recorded_at, station_id, catalog_version, answered_item_ids, verdict, confidence, "
    "true_item_id, new_item, view_count FROM feedback_records WHERE recorded_at >= ? ORDER BY id"
)
_SELECT_VIEWS = (
    "SELECT v.record_id, v.sha256, i.format FROM feedback_views v JOIN feedback_images i "
    "ON i.sha256 = v.sha256 JOIN feedback_records r ON r.id = v.record_id WHERE r.recorded_at >= ? "
    "ORDER BY v.record_id, v.position"
)
_SELECT_IMAGE = "SELECT data FROM feedback_images WHERE sha256 = ?"


@dataclass(frozen=True)
class StoredView:
    sha256: str
    format: str  # as read_header reports it: a key of IMAGE_EXTENSIONS

    @property
    def file_name(self) -> str:
        return f"{self.sha256}.{IMAGE_EXTENSIONS[self.format]}"


@dataclass(frozen=True)
class StoredRecord:
    record_id: int
    recorded_at: float  # Unix time of the commit's start
    station_id: str
    answer: AnswerSeen
    true_item_id: str
    new_item: bool
    views: tuple[StoredView, ...]


class FeedbackStore(ABC):
    """Durable feedback records. Every method raises UnavailableError when the store cannot be reached."""

    @abstractmethod
    def record(self, feedback: Feedback, formats: Sequence[str]) -> Receipt:
        """Write ``feedback`` (already checked: ``records.check_feedback`` gives ``formats``) in one
        transaction; returns once it is committed. A request id recorded before writes nothing."""

    @abstractmethod
    def records(self, since: float | None = None) -> list[StoredRecord]:
        """Every record committed at or after ``since`` (Unix time; None: all), oldest first."""

    @abstractmethod
    def image(self, sha256: str) -> bytes:
        """The stored bytes of a view."""

    @abstractmethod
    def describe(self) -> str:
        """For logs and errors: which store, without any password."""

    def close(self) -> None:  # noqa: B027 (a store that holds nothing open needs no close)
        """Release what the store holds open."""


class SqlFeedbackStore(FeedbackStore):
    """The statements both databases run; each subclass opens its connections and transactions."""

    blob_type: str
    id_column: str

    @abstractmethod
    def _transaction(self) -> Iterator[Any]:
        """A connection inside one transaction (a context manager), committed when the block ends; the
        schema exists. Database errors come out as UnavailableError."""

    def _sql(self, statement: str) -> str:
        return statement

    def _schema(self) -> list[str]:
        return [s.format(blob=self.blob_type, id_column=self.id_column) for s in _SCHEMA]

    def record(self, feedback: Feedback, formats: Sequence[str]) -> Receipt:
        answer = feedback.answer
        hashes = [hashlib.sha256(v).hexdigest() for v in feedback.views]
        with self._transaction() as db:
            row = db.execute(
                self._sql(_INSERT_RECORD),
                (
                    feedback.request_id or None,
                    time.time(),
                    feedback.station_id,
                    answer.catalog_version,
                    json.dumps(list(answer.item_ids)),
                    answer.verdict.value,
                    answer.confidence,
                    feedback.true_item_id,
                    feedback.new_item,
                    len(feedback.views),
                ),
            ).fetchone()
            if row is None:  # the request id is there already: this is a retry
                existing = db.execute(self._sql(_RECORD_OF_REQUEST), (feedback.request_id,)).fetchone()
                return Receipt(int(existing[0]), created=False)
            record_id = int(row[0])
            views = zip(feedback.views, hashes, formats, strict=True)
            for position, (data, sha, image_format) in enumerate(views):
                db.execute(self._sql(_INSERT_IMAGE), (sha, image_format, len(data), data))
                db.execute(self._sql(_INSERT_VIEW), (record_id, position, sha))
        return Receipt(record_id, created=True)

    def records(self, since: float | None = None) -> list[StoredRecord]:
        start = float("-inf") if since is None else since
        with self._transaction() as db:  # one snapshot for both queries
            rows = db.execute(self._sql(_SELECT_RECORDS), (start,)).fetchall()
            views: dict[int, list[StoredView]] = {}
            for record_id, sha, image_format in db.execute(self._sql(_SELECT_VIEWS), (start,)).fetchall():
                views.setdefault(int(record_id), []).append(StoredView(sha, image_format))
        records = []
        for row in rows:
            record_id, at, station, version, items, verdict, confidence, true_item, new_item, count = row
            stored = tuple(views.get(int(record_id), []))
            if len(stored) != count:  # a transaction commits all views or none: this is corruption
                raise UnavailableError(
                    f"{self.describe()}: record {record_id} has {len(stored)} of its {count} views"
                )
            answer = AnswerSeen(version, tuple(json.loads(items)), Verdict(verdict), confidence)
            records.append(
                StoredRecord(int(record_id), float(at), station, answer, true_item, bool(new_item), stored)
            )
        return records

    def image(self, sha256: str) -> bytes:
        with self._transaction() as db:
            row = db.execute(self._sql(_SELECT_IMAGE), (sha256,)).fetchone()
        if row is None:
            raise InvalidInputError(f"{self.describe()} holds no image {sha256}")
        return bytes(row[0])


class SqliteFeedbackStore(SqlFeedbackStore):
    """A file of its own; a connection per call (calls are rare and short), WAL so readers never block the
    writer, synchronous=FULL so a commit survives power loss, not only a crash of the process."""

    blob_type = "BLOB"
    id_column = "INTEGER PRIMARY KEY AUTOINCREMENT"  # ids are never reused, even after a delete

    def __init__(self, path: Path, busy_timeout: float = 10.0, create: bool = True) -> None:
        self.path = path
        self.busy_timeout = busy_timeout
        self.create = create
        self._ready = not create  # a store only read is never made, nor its tables

    def describe(self) -> str:
        return f"sqlite feedback store {self.path}"

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        uri = f"file:{quote(str(self.path))}?mode={'rwc' if self.create else 'rw'}"
        try:
            # isolation_level=None: no implicit transactions, the BEGIN below is the only one
            db = sqlite3.connect(uri, timeout=self.busy_timeout, isolation_level=None, uri=True)
        except sqlite3.Error as exc:
            if not self.create and not self.path.exists():
                raise NotFoundError(f"no feedback store at {self.path}") from None
            raise UnavailableError(f"{self.describe()} cannot be opened: {exc}") from None
        try:
            db.execute("PRAGMA synchronous=FULL")
            db.execute("PRAGMA foreign_keys=ON")
            if not self._ready:
                db.execute("PRAGMA journal_mode=WAL")  # kept in the file: set once
                for statement in self._schema():
                    db.execute(statement)
                self._ready = True
            db.execute("BEGIN IMMEDIATE")  # take the write lock now, not at the first write
            try:
                yield db
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")
        except sqlite3.Error as exc:
            raise UnavailableError(f"{self.describe()}: {exc}") from None
        finally:
            db.close()


class PostgresFeedbackStore(SqlFeedbackStore):
    """One connection, kept and shared under a lock (the Admin listener runs a few calls at a time);
    dropped on any error and opened again by the next call, so a restarted server is picked up. A lock
    held elsewhere (a request id inside another replica's transaction) is waited for ``lock_timeout``
    seconds at most, as SQLite's busy timeout: the call is then UnavailableError, not blocked."""

    blob_type = "BYTEA"
    id_column = "BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY"

    def __init__(
        self, dsn: str, connect_timeout: int = 5, create: bool = True, lock_timeout: float = 10.0
    ) -> None:
        try:
            import psycopg
        except ImportError:
            raise InvalidInputError(
                "a postgresql:// feedback store needs psycopg: pip install 'roboeye[postgres]'"
            ) from None
        self._psycopg = psycopg
        self.dsn = dsn
        self.connect_timeout = connect_timeout
        self.create = create
        self.lock_timeout = lock_timeout
        self._lock = threading.Lock()
        self._connection: Any = None
        try:
            params = psycopg.conninfo.conninfo_to_dict(dsn)
        except psycopg.ProgrammingError as exc:
            raise InvalidInputError(
                f"the feedback store DSN is not a PostgreSQL connection string: {exc}"
            ) from None
        self._described = "postgresql feedback store " + " ".join(
            f"{key}={params[key]}" for key in ("host", "port", "dbname", "user") if params.get(key)
        )

    def describe(self) -> str:
        return self._described

    def _sql(self, statement: str) -> str:
        return statement.replace("?", "%s")

    def _connect(self) -> Any:
        db = self._psycopg.connect(self.dsn, connect_timeout=self.connect_timeout, autocommit=True)
        db.execute("SELECT set_config('lock_timeout', %s, false)", (f"{round(self.lock_timeout * 1000)}ms",))
        if not self.create:
            return db
        with db.transaction():
            # replicas may start together: one of them creates the tables, the others wait for it
            db.execute("SELECT pg_advisory_xact_lock(hashtext('roboeye_feedback_schema'))")
            for statement in self._schema():
                db.execute(statement)
        return db

    @contextmanager
    def _transaction(self) -> Iterator[Any]:
        with self._lock:
            try:
                if self._connection is None or self._connection.closed:
                    self._connection = self._connect()
                with self._connection.transaction():
                    yield self._connection
            except self._psycopg.Error as exc:
                self._drop()
                raise UnavailableError(f"{self.describe()}: {str(exc).strip()}") from None

    def _drop(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def close(self) -> None:
        with self._lock:
            self._drop()


def open_store(dsn: str, create: bool = True) -> FeedbackStore:
    """The store a DSN names: ``sqlite:///PATH`` (PATH as given: ``sqlite:///data/feedback.db`` is
    relative, ``sqlite:////var/lib/roboeye/feedback.db`` absolute, as SQLAlchemy reads them) or
    ``postgresql://...`` / ``postgres://...``. Nothing is connected yet: a store that is down makes the
    calls that need it UNAVAILABLE, never the service that holds it. ``create=False`` (a reader, such as
    an export) never makes the SQLite file or the tables: a store that is not there is NotFoundError."""
    scheme = urlsplit(dsn).scheme
    if scheme == "sqlite":
        path = unquote(dsn.removeprefix("sqlite:///"))
        if not dsn.startswith("sqlite:///") or not path:
            raise InvalidInputError(f"a SQLite feedback store is sqlite:///PATH, got {dsn!r}")
        return SqliteFeedbackStore(Path(path), create=create)
    if scheme in ("postgresql", "postgres"):
        return PostgresFeedbackStore(dsn, create=create)
    raise InvalidInputError(
        f"unknown feedback store {dsn.split(':', 1)[0]!r}: use sqlite:///PATH or postgresql://..."
    )
