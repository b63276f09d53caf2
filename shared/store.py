"""Durable state of a service: the latest message per slot, in one SQLite file.

Why SQLite rather than an append-only log: every write is an atomic transaction (a ``kill -9``
in the middle of one leaves the previous state intact, no torn records to repair), "latest value
per slot" is a primary key instead of a compaction job, it is one file in the standard library,
and WAL mode makes a commit cheap (well under a millisecond here, at keyframe rates).

Items are stored as the same encoded bus messages the services exchange, so recovery reuses the
bus's validation: a row that no longer decodes is reported and skipped, never trusted.
Rows come back in the order they were last written, which replays the state faithfully.

A damaged file (truncated, garbage in its header, a page that fails SQLite's integrity check) is
never fatal: :meth:`MessageStore.open` moves it aside as ``<name>.corrupt-<UTC time>`` (with its
``-wal``/``-shm`` companions), logs one error line naming both files, and starts an empty store;
the service then rebuilds what it can from its peers' snapshots (README, "Crashes, restarts and
state"). A crash-loop on a file that can never open again helps nobody, and the damaged copy is
kept for whoever wants to look at it.
"""

from __future__ import annotations

import logging
import sqlite3
import time
from pathlib import Path

from shared.messages import Message

SCHEMA = """
CREATE TABLE IF NOT EXISTS items (
    slot TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    payload BLOB NOT NULL
);
CREATE INDEX IF NOT EXISTS items_seq ON items(seq);
CREATE TABLE IF NOT EXISTS blobs (
    slot TEXT PRIMARY KEY,
    data BLOB NOT NULL
);
"""


COMPANIONS = ("", "-wal", "-shm")  # SQLite's files for one WAL-mode database


class MessageStore:
    """Latest encoded message per slot (e.g. ``keyframe/12``, ``counts/3/4``), persisted."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")  # durable across process crashes; fsync at checkpoints
            self._db.executescript(SCHEMA)
            row = self._db.execute("SELECT COALESCE(MAX(seq), 0) FROM items").fetchone()
        except sqlite3.DatabaseError:
            self._db.close()
            raise
        self._seq = int(row[0])

    @classmethod
    def open(cls, path: str | Path, log: logging.Logger | None = None) -> MessageStore:
        """Open the store at ``path``; a damaged file is moved aside (logged) and an empty store begins."""
        path = Path(path)
        store = None
        try:
            store = cls(path)
            store.check()
            return store
        except sqlite3.DatabaseError as exc:
            if store is not None:
                store.close()
            moved = quarantine(path)
            (log or logging.getLogger("mopp.store")).error(
                f"state file {path} is damaged ({exc}); moved it aside to {moved.name} and starting with an "
                "empty state, rebuilt from the peers' snapshots")
            return cls(path)

    def check(self) -> None:
        """Raise sqlite3.DatabaseError unless SQLite's quick integrity check passes (linear in the file)."""
        problems = [row[0] for row in self._db.execute("PRAGMA quick_check")]
        if problems != ["ok"]:
            raise sqlite3.DatabaseError(f"integrity check failed: {'; '.join(problems[:3])[:200]}")

    def put(self, slot: str, message: Message) -> None:
        self._seq += 1
        self._db.execute("INSERT OR REPLACE INTO items(slot, seq, payload) VALUES (?, ?, ?)",
                         (slot, self._seq, message.encode()))

    def put_blob(self, slot: str, data: bytes) -> None:
        """Keep raw bytes under ``slot`` (arrays that are no bus message, e.g. keyframe features).

        Blobs are opaque to the store: the caller validates them when it reads them back.
        """
        self._db.execute("INSERT OR REPLACE INTO blobs(slot, data) VALUES (?, ?)", (slot, bytes(data)))

    def get_blob(self, slot: str) -> bytes | None:
        """The bytes last put under ``slot``, or None when there are none."""
        row = self._db.execute("SELECT data FROM blobs WHERE slot = ?", (slot,)).fetchone()
        return None if row is None else bytes(row[0])

    def items(self) -> list[tuple[str, bytes]]:
        """Every (slot, payload) in the order of their last write."""
        return [(slot, bytes(payload)) for slot, payload in
                self._db.execute("SELECT slot, payload FROM items ORDER BY seq")]

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM items").fetchone()[0])

    def close(self) -> None:
        self._db.close()


def quarantine(path: Path) -> Path:
    """Rename ``path`` (and its WAL companions) to ``<path>.corrupt-<UTC time>``; return the new main path."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    target = path.with_name(f"{path.name}.corrupt-{stamp}")
    n = 1
    while target.exists():  # two corruptions in one second: keep both copies
        target = path.with_name(f"{path.name}.corrupt-{stamp}-{n}")
        n += 1
    for suffix in COMPANIONS:
        source = path.with_name(path.name + suffix)
        if source.exists():
            source.rename(target.with_name(target.name + suffix))
    return target
