"""A real PostgreSQL server for the feedback tests: initdb in a temporary folder, listening only on a Unix
socket there, stopped when the tests end. Never a mock.

Found through ``pg_ctl`` on PATH or Debian's /usr/lib/postgresql/N/bin. initdb refuses root, so as root
the server runs as the ``postgres`` user (``runuser``). Without a server binary the PostgreSQL tests
skip, saying so, unless ROBOEYE_REQUIRE_POSTGRES=1 (``make test-deploy``, CI): then they fail.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

REQUIRE_ENV = "ROBOEYE_REQUIRE_POSTGRES"


def _unavailable(reason: str) -> None:
    if os.environ.get(REQUIRE_ENV) == "1":
        pytest.fail(f"{reason} ({REQUIRE_ENV}=1: the PostgreSQL tests must run)")
    pytest.skip(
        f"{reason}: the PostgreSQL feedback store tests need a server (Debian: apt-get install postgresql)"
    )


def server_bindir() -> Path | None:
    on_path = shutil.which("pg_ctl")
    if on_path:
        return Path(on_path).parent
    versions = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"), key=lambda p: int(p.split("/")[4]))
    return Path(versions[-1]).parent if versions else None


class PostgresServer:
    """``start()`` makes and starts a cluster; ``dsn(db)`` connects to a database of it over its socket."""

    def __init__(self) -> None:
        bindir = server_bindir()
        if bindir is None:
            _unavailable("no PostgreSQL server binaries (pg_ctl) found")
        try:
            import psycopg  # noqa: F401
        except ImportError:
            _unavailable("psycopg is not installed (pip install 'roboeye[postgres]')")
        self.bindir = bindir
        self.folder = Path(tempfile.mkdtemp(prefix="roboeye-pg-"))
        self.data = self.folder / "data"
        self._as: list[str] = []
        if os.geteuid() == 0:
            try:
                user = pwd.getpwnam("postgres")
            except KeyError:
                _unavailable("running as root and there is no 'postgres' user to run the server as")
            os.chown(self.folder, user.pw_uid, user.pw_gid)
            self._as = ["runuser", "-u", "postgres", "--"]
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "roboeye", "--no-sync", "-E", "UTF8")
        self.start()

    def _run(self, tool: str, *args: str) -> None:
        done = subprocess.run([*self._as, str(self.bindir / tool), *args], capture_output=True, text=True)
        if done.returncode != 0:
            _unavailable(f"{tool} failed ({done.returncode}): {(done.stderr or done.stdout).strip()[-500:]}")

    def start(self) -> None:
        options = f"-k {self.folder} -c listen_addresses='' -c max_connections=40"
        self._run(
            "pg_ctl", "-D", str(self.data), "-o", options, "-l", str(self.folder / "log"), "-w", "start"
        )

    def stop(self) -> None:
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")

    def dsn(self, database: str = "postgres") -> str:
        return f"postgresql://roboeye@/{database}?host={self.folder}"

    def new_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(self.dsn(), autocommit=True) as db:
            db.execute(f'DROP DATABASE IF EXISTS "{name}"')
            db.execute(f'CREATE DATABASE "{name}"')
        return self.dsn(name)

    def remove(self) -> None:
        try:
            self.stop()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


def jpeg(seed: int, side: int = 64) -> bytes:
    """A small JPEG of seeded noise: distinct seeds give distinct bytes."""
    import io

    import numpy as np
    from PIL import Image

    pixels = np.random.default_rng(seed).integers(0, 255, (side, side, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="JPEG")
    return buffer.getvalue()


def row_counts(dsn: str) -> dict[str, int]:
    """Rows of each feedback table, read with the database's own client, not the store; zeros before the
    store has made its tables."""
    if dsn.startswith("sqlite:///"):
        import sqlite3

        db = sqlite3.connect(dsn.removeprefix("sqlite:///"))
        try:
            present = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            return _counts(db, present)
        finally:
            db.close()
    import psycopg

    with psycopg.connect(dsn) as db:
        return _counts(db, {r[0] for r in db.execute("SELECT tablename FROM pg_tables")})


def _counts(db, present: set[str]) -> dict[str, int]:
    tables = ("feedback_images", "feedback_records", "feedback_views")
    return {t: db.execute(f"SELECT count(*) FROM {t}").fetchone()[0] if t in present else 0 for t in tables}
