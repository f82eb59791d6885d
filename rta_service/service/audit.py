"""The decision audit log's writer: a record per decision, written off the hot path, rotated by size.

The deciding thread calls :meth:`AuditLog.put` with the record's tuple: it is copied at once into
the next row of a preallocated ring (:mod:`~rta_service.service.audit_rows`: no encoding, no I/O,
no lock, nothing of the request or the reply held afterwards) and, once ``flush_records`` are
pending, an event is set. The writer thread wakes on that event or after ``flush_ms``, takes every
published row in claim order, numbers them (``record``: one counter per service run, so a file's
records are in decision order), encodes them as one column block (a field's values for the whole
block at once, so the writer's CPU, taken from the deciding threads by the interpreter lock, is a
few C loops a block rather than Python work a record) and writes it with one ``os.write``.

Failure never reaches a decision: a full queue (the writer fell behind), a failed write (a full or
failing disk) or a closed log count the record as **dropped** (the status' ``audit`` section, a
warning at most once a second, and the next block's ``dropped`` map, so replay sees the gap). A
failed write is cut back off the file (``ftruncate`` to the last whole frame) so the file stays
readable; if that fails too, the next block starts a new file. Only a path that cannot be opened at
start-up is an error (:class:`~rta_service.service.config.ConfigError`): a service asked to keep
an audit log does not start without one. Whether a failing audit should stop decisions instead
(fail-closed) is answered in docs/audit.md: no, a decision is the safety function, the log its
record.

Durability: on SIGTERM :meth:`close` drains the queue, writes, ``fsync``s and closes. On SIGKILL
the records not yet written are lost: those decided since the writer's last drain (fewer than
``flush_records``, and at most ``flush_ms`` of traffic, while the writer keeps up) plus the block
it was encoding. Each write reaches the OS at once, so a killed *process* loses nothing written;
a lost *machine* loses what the OS had not written back (fsync runs at close only).
"""

from __future__ import annotations

import collections
import logging
import os
import stat
import threading
import time
import uuid
from typing import Any, Callable

from rta_service.service import audit_format as F
from rta_service.service import audit_rows as R
from rta_service.service.config import AuditSettings, ConfigError

log = logging.getLogger("rta_service.service")

MAX_PENDING = 16384  # records queued for the writer at most (the row ring: a power of two); beyond, dropped and counted
WARN_EVERY_S = 1.0  # a dropped record is logged at most this often
CLOSE_TIMEOUT_S = 10.0  # close() waits this long for the writer's last drain (a hung disk must not hang shutdown)

# A queued record: (kind, op, agent, seq, t, x, u_des, dt, reply, code, message, at). Built by the host.
Record = tuple


def _is_regular(path: str) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:  # absent, or not reachable (a parent that is not a directory): opening it will say why
        return False


def rotated_name(path: str, i: int) -> str:
    """The i-th file of a log (0: the current one, ``path``; i >= 1: ``path.i``, older with i)."""
    return path if i == 0 else f"{path}.{i}"


class NullAudit:
    """No audit log: every record is ignored (the default)."""

    enabled = False

    def put(self, rec: Record) -> None:
        return None

    def bind(self, identity: Callable[[], tuple[Any, Any]]) -> None:
        return None

    def start(self) -> None:
        return None

    def close(self) -> None:
        return None

    def status(self) -> dict:
        return {"enabled": False, "path": None}


class AuditLog:
    """The rotating audit log of one service run (:mod:`~rta_service.service.audit_format` frames)."""

    enabled = True

    def __init__(self, settings: AuditSettings, header: dict):
        if not settings.path:
            raise ConfigError("audit.path", "no audit log path")
        self.path = str(settings.path)
        self.settings = settings
        self._header = dict(header)
        try:
            F.pack(self._header)
        except Exception as exc:  # noqa: BLE001 - e.g. a TOML datetime in the options
            raise ConfigError("audit", f"the configuration cannot be written to the audit header: {exc}") from None
        self._session = uuid.uuid4().hex
        # the queue: rows the deciding threads fill in place (audit_rows: why not a queue of records)
        self._flush_records = int(settings.flush_records)
        self._flush_s = settings.flush_ms / 1000.0
        self._wake = threading.Event()  # set by the ring's put once flush_records are pending
        self._ring = R.RowRing(MAX_PENDING, self._wake, self._flush_records, self._refused)
        self.put = self._ring.put  # the hot path is the ring's own put: one Python call a record, not two
        self._stop = threading.Event()
        self._closed = False
        self._drop_lock = threading.Lock()
        self._drops_unreported: collections.Counter = collections.Counter()
        self._last_warned = 0.0
        self._identity: Callable[[], tuple[Any, Any]] = lambda: (None, None)
        self.written = 0
        self.dropped = 0
        self.last_error: str | None = None
        self._record_no = 0
        self._file_index = 0
        self._fd: int | None = None
        self._size = 0
        if _is_regular(self.path) and os.path.getsize(self.path) > 0:
            self._shift()  # a previous run's log is kept (rotated), never overwritten
        self._open(startup=True)
        self._thread = threading.Thread(target=self._run, name="rta-audit", daemon=True)

    # ------------------------------------------------------------------ the hot path
    def put(self, rec: Record) -> None:
        """Copy one record into the queue's next row (never blocks, never raises, takes no lock). Never
        called on an instance: ``__init__``'s instance attribute ``self.put = self._ring.put``
        (:meth:`~rta_service.service.audit_rows.RowRing.put`) shadows it; this is its description."""
        self._ring.put(rec)

    def _refused(self, rec, why: str) -> None:
        """The ring did not keep ``rec``: counted dropped, with why."""
        self._drop(_by_agent([rec]), "audit log closed" if why == R.CLOSED else f"audit queue full ({MAX_PENDING} records)"
                   if why == R.FULL else f"not an audit record: {rec!r:.100}", count=1)

    def drain_soon(self) -> None:
        """Wake the writer now (as ``flush_records`` pending would): benches and tests that wait for a write."""
        self._wake.set()

    # ------------------------------------------------------------------ lifecycle
    def bind(self, identity: Callable[[], tuple[Any, Any]]) -> None:
        """Where the writer reads the replica id: ``identity() -> (instance_id, replica)`` (the host's outlet)."""
        self._identity = identity

    def start(self) -> None:
        """Write the first file's header (a run with no decision still leaves a readable log) and start the writer."""
        if self._thread.is_alive() or self._closed:
            return
        if self._fd is not None and self._size == 0:
            try:
                instance, replica = self._identity()
            except Exception:  # noqa: BLE001
                instance, replica = None, None
            self._write(b"", instance, replica, self._record_no)  # a failure: the first block writes it
        self._thread.start()

    def close(self) -> None:
        """Drain, write, fsync and close (idempotent): nothing queued before this is lost."""
        if self._closed:
            return
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout=CLOSE_TIMEOUT_S)
        self._closed = self._ring.closed = True
        if self._thread.is_alive():  # stuck in a write (a hung disk): shut down anyway, the rest counted as lost
            rows, lost = self._ring.take(final=True)
            left = _by_agent(rows)
            left.update({"?": lost} if lost else {})
            self._drop(dict(left), f"the writer did not finish within {CLOSE_TIMEOUT_S:g} s", count=len(rows) + lost)
            return
        self._write_pending(final=True)  # never started, or a record that came in after the writer's last drain
        self._close_file()

    def status(self) -> dict:
        return {"enabled": True, "path": self.path, "session": self._session, "records_written": self.written,
                "dropped": self.dropped, "pending": self._ring.pending(), "last_error": self.last_error,
                "file_index": self._file_index, "file_bytes": self._size, "max_bytes": self.settings.max_bytes,
                "keep": self.settings.keep, "flush_records": self.settings.flush_records,
                "flush_ms": self.settings.flush_ms, "format": f"msgpack column frames v{F.FORMAT_VERSION}"}

    # ------------------------------------------------------------------ the writer thread
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._flush_s)
            self._wake.clear()
            try:
                self._write_pending()
            except Exception as exc:  # noqa: BLE001 - the writer never dies
                self._note_error(f"{type(exc).__name__}: {exc}")
        self._write_pending()

    def _write_pending(self, final: bool = False) -> None:
        recs, lost = self._ring.take(final)
        if lost:  # claimed by a thread that never published its row (only at close)
            self._drop({"?": lost}, "a record was still being queued when the log closed")
        with self._drop_lock:
            drops, self._drops_unreported = dict(self._drops_unreported), collections.Counter()
        if not recs and not drops:
            return
        try:
            instance, replica = self._identity()
        except Exception:  # noqa: BLE001
            instance, replica = None, None
        first = self._record_no
        try:
            payload = R.columns(recs, range(first, first + len(recs)))  # one column a field: C loops
        except Exception as exc:  # noqa: BLE001 - a record that is not one (a caller's bug): counted, never silent
            self._drop(dict(_by_agent(recs)),
                       f"a block could not be encoded: {type(exc).__name__}: {exc}", count=len(recs))
            with self._drop_lock:
                self._drops_unreported.update(drops)
            return
        self._record_no += len(recs)
        payload.update(kind="block", instance=instance, replica=replica, dropped=drops)
        block = F.frame(payload)
        if not self._write(block, instance, replica, first):
            failed = _by_agent(recs)
            failed.update(drops)  # the drops this block was to report are reported by the next one
            self._drop(dict(failed), self.last_error or "write failed", count=len(recs))
            return
        self.written += len(recs)

    # ------------------------------------------------------------------ files
    def _header_frame(self, first_record: int, instance=None, replica=None) -> bytes:
        h = dict(self._header, kind="header", format=F.FORMAT_VERSION, session=self._session,
                 file_index=self._file_index, first_record=first_record, created_at=time.time(),
                 pid=os.getpid(), instance=instance, replica=replica)
        return F.frame(h)

    def _open(self, startup: bool = False) -> None:
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            if startup:
                raise ConfigError("audit.path", f"cannot open the audit log {self.path!r}: {exc.strerror or exc} "
                                                "(give a writable file path with --audit-log or [audit] path)") from None
            self._fd = None
            self._note_error(f"cannot open {self.path!r}: {exc}")
            return
        self._size = 0

    def _write(self, block: bytes, instance, replica, first_record: int) -> bool:
        """Write one block (after a header when the file is new, rotating first when it would outgrow
        max_bytes); False when it could not be written (the file is cut back to its last whole frame)."""
        if self._fd is not None and self._size > 0 and self._size + len(block) > self.settings.max_bytes \
                and _is_regular(self.path):
            self._rotate()
        if self._fd is None:
            self._open()
            if self._fd is None:
                return False
        data = block if self._size > 0 else self._header_frame(first_record, instance, replica) + block
        try:
            done = os.write(self._fd, data)
            if done != len(data):
                raise OSError(f"short write ({done} of {len(data)} bytes)")
        except OSError as exc:
            self._note_error(f"writing {self.path!r}: {exc}")
            try:
                os.ftruncate(self._fd, self._size)  # a torn frame would end the file's readable part
            except OSError:
                self._close_file(sync=False)  # the next block starts a new file
            return False
        self._size += len(data)
        return True

    def _rotate(self) -> None:
        # no fsync here: it can block the writer for 100 ms on a busy disk, and records pile up behind
        # it (what a SIGKILL would then lose); each write is already in the OS, close() fsyncs the last file
        self._close_file(sync=False)
        self._shift()
        self._file_index += 1
        self._open()

    def _shift(self) -> None:
        """path -> path.1 -> path.2 ...; the file beyond ``keep`` is replaced (``os.replace``: a kill
        in the middle leaves every file that was not due to go, under one name or the next)."""
        keep = int(self.settings.keep)
        try:
            if keep == 1:
                os.remove(self.path)
                return
            for i in range(keep - 2, -1, -1):
                src = rotated_name(self.path, i)
                if os.path.exists(src):
                    os.replace(src, rotated_name(self.path, i + 1))
        except OSError as exc:
            self._note_error(f"rotating {self.path!r}: {exc}")

    def _close_file(self, sync: bool = True) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            if sync:
                os.fsync(fd)
        except OSError as exc:
            if _is_regular(self.path):
                self._note_error(f"fsync {self.path!r}: {exc}")
        finally:
            os.close(fd)

    # ------------------------------------------------------------------ failures
    def _note_error(self, text: str) -> None:
        self.last_error = text

    def _drop(self, by_agent: dict, reason: str, count: int | None = None) -> None:
        n = sum(by_agent.values()) if count is None else count
        with self._drop_lock:
            self.dropped += n
            self._drops_unreported.update(by_agent)
            self.last_error = reason
            now = time.monotonic()
            warn = now - self._last_warned >= WARN_EVERY_S
            if warn:
                self._last_warned = now
        if warn:
            log.warning("audit log %s: %d record(s) dropped (%d in all): %s", self.path, n, self.dropped, reason)


def _by_agent(recs) -> collections.Counter:
    """Lost records by agent, for the status and the next block's ``dropped`` map (replay's gap report):
    a team record (its agent field the members' names joined by commas) counts once for each member,
    whose decisions were all lost with it; anything else once under its agent ("?" if it has none)."""
    out: collections.Counter = collections.Counter()
    for r in recs:  # a record tuple, or the writer's row of one (a fast row or a Slow: kind first, agent third)
        whole = isinstance(r, tuple) and len(r) > 2
        agent = str(r[2]) if whole else "?"
        out.update(agent.split(",") if whole and r[0] == F.TEAM else (agent,))
    return out


def header_for(cfg, scenario, agents: list[str], version: str) -> dict:
    """What every file of the log starts with: enough to rebuild the same filters (replay)."""
    import dataclasses

    return {"service": cfg.name, "scenario": cfg.scenario, "scenario_name": str(getattr(scenario, "name", "?")),
            "scenario_options": dict(cfg.scenario_options), "filter_kind": cfg.filter_kind,
            "filter_options": dict(cfg.filter_options), "version": version, "config": dataclasses.asdict(cfg),
            "agents": list(agents), "state_dim": int(scenario.state_dim), "control_dim": int(scenario.control_dim)}
