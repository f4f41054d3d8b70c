"""The fault history on disk: SQLite (stdlib sqlite3), WAL, a versioned schema.

What holds:

* One database holds every robot's records, keyed by ``robot``; several managers and the
  offline `faults` command may open it at once (SQLite locking, a busy timeout).
* Every change of a record is one transaction (``BEGIN IMMEDIATE`` ... ``COMMIT``): the row,
  its history line and the event that caused it are committed together or not at all.
  With ``journal_mode=WAL`` and ``synchronous=FULL`` a committed transaction survives a
  kill -9 of the process (and a power cut); an uncommitted one leaves nothing.
* Ids come from ``AUTOINCREMENT``: never reused, so a restart continues them.
* The managed nodes' own events (str/node_events: lifecycle transitions, thresholds
  reloads accepted or refused) are kept beside the records, one row each, unique on
  (node, kind, transition, stamp).
* Events are stored with a unique key (robot, profile, kind, step, stamp): the same
  FaultEvent delivered again (str/fault is latched, a restarted manager gets the last ones
  again) is recognised and applied once.
* The schema version is ``PRAGMA user_version`` and a ``migrations`` table (one row per
  applied migration). The node migrates an older database forward in one transaction per
  step; a database newer than this code, or not a fault database, is refused in one line.
  The offline command refuses any version but :data:`SCHEMA_VERSION`.
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import time

from .faults import FIELDS, Change, FaultError, FaultRecord, merge_operator

SCHEMA_VERSION = 1
# version -> (description, statements); a new version appends one entry (never edits one).
MIGRATIONS: dict[int, tuple[str, tuple[str, ...]]] = {
    1: ('fault records, their events and history', (
        """CREATE TABLE records (
             id INTEGER PRIMARY KEY AUTOINCREMENT,
             robot TEXT NOT NULL, channel TEXT NOT NULL,
             state TEXT NOT NULL CHECK (state IN ('detected', 'confirmed', 'cleared')),
             kind TEXT NOT NULL, severity TEXT NOT NULL,
             profiles TEXT NOT NULL, active TEXT NOT NULL,
             first_step INTEGER NOT NULL, last_step INTEGER NOT NULL,
             first_stamp REAL NOT NULL, last_stamp REAL NOT NULL, events INTEGER NOT NULL,
             confirmed_step INTEGER, confirm_reason TEXT NOT NULL,
             acknowledged INTEGER NOT NULL, ack_by TEXT NOT NULL, ack_why TEXT NOT NULL,
             ack_at REAL,
             cleared_by TEXT NOT NULL, clear_why TEXT NOT NULL, cleared_at REAL,
             cleared_step INTEGER,
             freeze TEXT NOT NULL, bag_path TEXT NOT NULL, bag_state TEXT NOT NULL,
             created_at REAL NOT NULL, updated_at REAL NOT NULL)""",
        'CREATE INDEX records_open ON records (robot, state)',
        """CREATE TABLE events (
             seq INTEGER PRIMARY KEY AUTOINCREMENT,
             record_id INTEGER REFERENCES records (id),
             robot TEXT NOT NULL, profile TEXT NOT NULL, kind TEXT NOT NULL,
             step INTEGER NOT NULL, stamp_ns INTEGER NOT NULL,
             statistic REAL NOT NULL, statistic_threshold REAL NOT NULL,
             detail TEXT NOT NULL, received_at REAL NOT NULL,
             UNIQUE (robot, profile, kind, step, stamp_ns))""",
        """CREATE TABLE history (
             seq INTEGER PRIMARY KEY AUTOINCREMENT,
             record_id INTEGER NOT NULL REFERENCES records (id),
             at REAL NOT NULL, change TEXT NOT NULL, state TEXT NOT NULL,
             by TEXT NOT NULL, why TEXT NOT NULL)""",
        """CREATE TABLE node_events (
             seq INTEGER PRIMARY KEY AUTOINCREMENT,
             robot TEXT NOT NULL, node TEXT NOT NULL, kind TEXT NOT NULL,
             transition TEXT NOT NULL, state TEXT NOT NULL, success INTEGER NOT NULL,
             path TEXT NOT NULL, sha256 TEXT NOT NULL, step INTEGER NOT NULL,
             message TEXT NOT NULL, stamp_ns INTEGER NOT NULL, received_at REAL NOT NULL,
             UNIQUE (node, kind, transition, stamp_ns))""",
    )),
}
_JSON_FIELDS = ('profiles', 'active', 'freeze')
_BOOL_FIELDS = ('acknowledged',)
BUSY_TIMEOUT_S = 10.0


def default_database() -> str:
    """$ROS_HOME/str_faults.sqlite (ROS_HOME defaults to ~/.ros, as ROS logs do)."""
    home = os.environ.get('ROS_HOME') or os.path.join(os.path.expanduser('~'), '.ros')
    return os.path.join(home, 'str_faults.sqlite')


class StoreError(ValueError):
    """A database that cannot be used as asked; the message names the file and why."""


def _row(rec: FaultRecord) -> dict:
    d = rec.as_dict()
    for k in _JSON_FIELDS:
        d[k] = json.dumps(d[k], sort_keys=True, allow_nan=False, default=float)
    for k in _BOOL_FIELDS:
        d[k] = int(d[k])
    return d


def _record(row: sqlite3.Row) -> FaultRecord:
    d = {k: row[k] for k in FIELDS}
    for k in _JSON_FIELDS:
        d[k] = json.loads(d[k])
    for k in _BOOL_FIELDS:
        d[k] = bool(d[k])
    return FaultRecord(**d)


class FaultStore:
    """The database at ``path``. ``migrate=True`` (the node) creates or migrates it;
    ``migrate=False`` (the offline command) requires it to exist at SCHEMA_VERSION;
    ``readonly`` opens it without writing anything."""

    def __init__(self, path, *, migrate: bool = True, readonly: bool = False):
        self.path = os.fspath(path)
        self.db = None
        self._last_event = None
        if not migrate and not os.path.isfile(self.path):
            raise StoreError(f'fault database {self.path} does not exist')
        if migrate:
            parent = os.path.dirname(os.path.abspath(self.path))
            if not os.path.isdir(parent):
                raise StoreError(f'fault database {self.path}: folder {parent} does not exist')
        try:
            if readonly:
                self.db = sqlite3.connect(f'file:{self.path}?mode=ro', uri=True,
                                          timeout=BUSY_TIMEOUT_S, isolation_level=None)
            else:
                self.db = sqlite3.connect(self.path, timeout=BUSY_TIMEOUT_S,
                                          isolation_level=None)
            self.db.row_factory = sqlite3.Row
            version = self.db.execute('PRAGMA user_version').fetchone()[0]
            self._refuse(version, migrate)           # before anything is written to it
            if not readonly:
                self.db.execute('PRAGMA journal_mode=WAL')
                self.db.execute('PRAGMA synchronous=FULL')
            self.db.execute('PRAGMA foreign_keys=ON')
        except sqlite3.DatabaseError as exc:
            self.close()
            raise StoreError(f'fault database {self.path}: {exc}') from None
        except StoreError:
            self.close()
            raise
        for v in range(version + 1, SCHEMA_VERSION + 1):
            self._migrate(v)
        self._data_version = self.data_version()

    # ------------------------------------------------------------------ schema
    def _tables(self) -> set[str]:
        return {r[0] for r in self.db.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table'")}

    def _refuse(self, version: int, migrate: bool) -> None:
        """StoreError for a file this program must not use (nothing written yet)."""
        tables = self._tables() - {'sqlite_sequence'}
        if version == 0 and tables:
            raise StoreError(f'fault database {self.path}: not a fault database (tables '
                             f'{", ".join(sorted(tables))}, no schema version)')
        if version > SCHEMA_VERSION:
            raise StoreError(f'fault database {self.path}: schema version {version} is newer '
                             f'than this program\'s {SCHEMA_VERSION}; use a newer version')
        if version < SCHEMA_VERSION and not migrate:
            raise StoreError(f'fault database {self.path}: schema version {version}, '
                             f'expected {SCHEMA_VERSION} (the fault_manager node '
                             'migrates it when it starts)')

    def _migrate(self, version: int) -> None:
        description, statements = MIGRATIONS[version]
        with self.transaction():
            if version == 1:
                self.db.execute('CREATE TABLE IF NOT EXISTS migrations (version INTEGER '
                                'PRIMARY KEY, applied_at REAL NOT NULL, description TEXT '
                                'NOT NULL)')
            for sql in statements:
                self.db.execute(sql)
            self.db.execute('INSERT INTO migrations VALUES (?, ?, ?)',
                            (version, time.time(), description))
            self.db.execute(f'PRAGMA user_version = {int(version)}')

    def schema_version(self) -> int:
        return self.db.execute('PRAGMA user_version').fetchone()[0]

    def migrations(self) -> list[tuple[int, float, str]]:
        return [tuple(r) for r in self.db.execute('SELECT * FROM migrations ORDER BY version')]

    # ------------------------------------------------------------------ writing
    @contextlib.contextmanager
    def transaction(self):
        """One transaction: committed when the block ends, rolled back if it raises."""
        try:
            self.db.execute('BEGIN IMMEDIATE')
        except sqlite3.OperationalError as exc:
            raise StoreError(f'fault database {self.path}: {exc}') from None
        try:
            yield self
        except BaseException:
            self.db.execute('ROLLBACK')
            raise
        else:
            self.db.execute('COMMIT')

    def add_event(self, ev, at: float) -> bool:
        """Store a FaultEvent (inside a transaction); False if it was stored already."""
        cur = self.db.execute(
            'INSERT OR IGNORE INTO events (robot, profile, kind, step, stamp_ns, statistic, '
            'statistic_threshold, detail, received_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)',
            (ev.robot, ev.profile, ev.kind, int(ev.step), int(round(ev.stamp * 1e9)),
             float(ev.statistic), float(ev.statistic_threshold), ev.detail, at))
        self._last_event = cur.lastrowid if cur.rowcount else None
        return cur.rowcount == 1

    def link_event(self, record_id: int) -> None:
        """Attach the event stored last by add_event to a record."""
        if self._last_event is not None:
            self.db.execute('UPDATE events SET record_id = ? WHERE seq = ?',
                            (record_id, self._last_event))

    def save(self, change: Change) -> FaultRecord:
        """Write a changed record and its history line (inside a transaction). A new record
        (id None) gets its id here; an existing one first takes the operator fields another
        process may have written (faults.merge_operator)."""
        rec = change.record
        if rec.id is not None:
            stored = self.get(rec.id)
            if stored is not None:
                merge_operator(rec, stored)
        row = _row(rec)
        if rec.id is None:
            cols = [k for k in FIELDS if k != 'id']
            cur = self.db.execute(f'INSERT INTO records ({", ".join(cols)}) VALUES '
                                  f'({", ".join("?" * len(cols))})', [row[k] for k in cols])
            rec.id = cur.lastrowid
        else:
            cols = [k for k in FIELDS if k != 'id']
            self.db.execute(f'UPDATE records SET {", ".join(f"{k} = ?" for k in cols)} '
                            'WHERE id = ?', [row[k] for k in cols] + [rec.id])
        self.db.execute('INSERT INTO history (record_id, at, change, state, by, why) VALUES '
                        '(?, ?, ?, ?, ?, ?)', (rec.id, rec.updated_at, change.what, rec.state,
                                               change.by, change.why))
        return rec

    def operate(self, rid: int, action, who: str, why: str, at: float | None = None) -> Change:
        """An operator action (faults.acknowledge / faults.clear) on record ``rid``, in its
        own transaction; FaultError for an unknown id or an action that does not apply."""
        at = time.time() if at is None else at
        with self.transaction():
            rec = self.get(rid)
            if rec is None:
                raise FaultError(f'no fault record {rid} in {self.path}')
            change = action(rec, who, why, at)
            self.save(change)
        return change

    NODE_EVENT_FIELDS = ('robot', 'node', 'kind', 'transition', 'state', 'success', 'path',
                         'sha256', 'step', 'message', 'stamp_ns')

    def add_node_event(self, at: float, **event) -> bool:
        """A managed node's lifecycle transition or thresholds reload (str/node_events), in
        its own transaction; False if it was stored already (the topic is latched)."""
        values = [event[k] for k in self.NODE_EVENT_FIELDS]
        with self.transaction():
            cur = self.db.execute(
                f'INSERT OR IGNORE INTO node_events ({", ".join(self.NODE_EVENT_FIELDS)}, '
                f'received_at) VALUES ({", ".join("?" * (len(values) + 1))})',
                [*values, at])
        return cur.rowcount == 1

    def node_events(self, robot: str | None = None) -> list[dict]:
        sql, args = 'SELECT * FROM node_events', []
        if robot is not None:
            sql, args = sql + ' WHERE robot = ?', [robot]
        rows = [dict(r) for r in self.db.execute(sql + ' ORDER BY seq', args)]
        for r in rows:
            r['success'] = bool(r['success'])
        return rows

    # ------------------------------------------------------------------ reading
    def get(self, rid: int) -> FaultRecord | None:
        row = self.db.execute('SELECT * FROM records WHERE id = ?', (int(rid),)).fetchone()
        return None if row is None else _record(row)

    def records(self, *, robot: str | None = None, state: str | None = None,
                open_only: bool = False, after_id: int = 0,
                newest: int | None = None) -> list[FaultRecord]:
        """Records in id order; ``newest``: only the last that many."""
        sql, args = 'SELECT * FROM records WHERE id > ?', [int(after_id)]
        if robot is not None:
            sql, args = sql + ' AND robot = ?', args + [robot]
        if state is not None:
            sql, args = sql + ' AND state = ?', args + [state]
        if open_only:
            sql += " AND state != 'cleared'"
        if newest is not None:
            rows = self.db.execute(sql + ' ORDER BY id DESC LIMIT ?', args + [int(newest)])
            return [_record(r) for r in reversed(rows.fetchall())]
        return [_record(r) for r in self.db.execute(sql + ' ORDER BY id', args)]

    def history(self, rid: int | None = None, after_seq: int = 0) -> list[dict]:
        sql, args = 'SELECT * FROM history WHERE seq > ?', [int(after_seq)]
        if rid is not None:
            sql, args = sql + ' AND record_id = ?', args + [int(rid)]
        return [dict(r) for r in self.db.execute(sql + ' ORDER BY seq', args)]

    def events(self, rid: int) -> list[dict]:
        return [dict(r) for r in self.db.execute(
            'SELECT * FROM events WHERE record_id = ? ORDER BY seq', (int(rid),))]

    def last_history_seq(self) -> int:
        return self.db.execute('SELECT COALESCE(MAX(seq), 0) FROM history').fetchone()[0]

    def data_version(self) -> int:
        """Changes when another connection commits (PRAGMA data_version)."""
        return self.db.execute('PRAGMA data_version').fetchone()[0]

    def changed_elsewhere(self) -> bool:
        v = self.data_version()
        changed, self._data_version = v != self._data_version, v
        return changed

    def close(self) -> None:
        if self.db is not None:
            self.db.close()
            self.db = None
