"""The audit log's row ring (rta_service/service/audit_rows.py): same bytes as the record encoder,
nothing of a decision held after ``put``, nothing lost or reordered, no lock on the hot path.

In-process and fast (well under a second of CPU): the served path is covered by tests/test_audit.py.
"""

from __future__ import annotations

import gc
import threading

import numpy as np
import pytest

from rta_service.service import audit_format as F
from rta_service.service import audit_rows as R
from rta_service.service.audit import AuditLog
from rta_service.service.config import AuditSettings, ServiceConfig
from rta_service.service.demo import make_scenario
from rta_service.service import host as H

NAN_PAYLOAD = float(np.frombuffer(bytes.fromhex("7ff8000000000123"), dtype=">f8")[0])
ODD = [5e-324, -0.0, float("inf"), -float("inf"), NAN_PAYLOAD, 1.0 / 3.0, 1.7976931348623157e308]


def _reply(i: int, **extra) -> dict:
    names = ("wall", "speed") if i % 3 else ("other",)
    rep = {"v": 1, "seq": i, "u": [ODD[i % 7], -0.0, 0.1 * i], "intervening": bool(i % 2),
           "active": ["wall"] if i % 2 else [], "values": {n: ODD[(i + k) % 7] for k, n in enumerate(names)},
           "status": "ok" if i % 4 else "infeasible", "fallback": None if i % 4 else "backup",
           "latency_us": 1.0 / (i + 3)}
    rep.update(extra)
    return rep


def _decision(i: int, n: int = 7) -> tuple:
    """A decision record as the host queues it: the request's arrays, the reply dict."""
    x = np.array([ODD[(i + k) % 7] for k in range(n)])
    reply = _reply(i, stale=["agent2"]) if i % 5 == 0 else _reply(i)
    return (F.DECIDE if i % 6 else F.RETRY, F.OP_FILTER if i % 2 else F.OP_DESIRED, f"agent{i % 3}", i,
            i * 0.05 + 1e-300, x, np.array([0.1 / 3.0, -0.0, ODD[i % 7]]), 0.05 + 1e-17, reply, None, None,
            1.5e9 + i)


def _refusal(i: int) -> tuple:
    return (F.REFUSED, F.OP_FILTER, "agent1", i, None, None, None, None, None, "invalid_input", "x: NaN", 1.5e9 + i)


def _taken_frame(recs: list[tuple]) -> bytes:
    ring = R.RowRing(64)
    for r in recs:
        assert ring.put(r) is None
    rows, lost = ring.take()
    assert lost == 0 and len(rows) == len(recs)
    return F.pack(R.columns(rows, range(100, 100 + len(rows))))


@pytest.mark.parametrize("name, recs", [
    ("decisions only (the fast path)", [_decision(i) for i in range(30)]),
    ("vectors of two lengths", [_decision(i, n=7 if i % 2 else 4) for i in range(12)]),
    ("a refusal and a reset among them (the record path)",
     [_decision(0), _refusal(1), _decision(2),
      (F.RESET, F.OP_RESET, "*", None, None, None, None, None, None, None, None, 1.5e9), _decision(4)]),
    ("a float32 state (the record path)", [_decision(0), _decision(1)[:5] + (np.zeros(7, np.float32),)
                                           + _decision(1)[6:]]),
])
def test_rows_encode_to_the_same_bytes_as_the_records(name, recs):
    """The block the writer builds from rows is, byte for byte, the block audit_format.columns builds
    from the records themselves (so the format, the CRC and replay are unchanged)."""
    want = F.pack(F.columns(recs, range(100, 100 + len(recs))))
    assert _taken_frame(recs) == want


def test_the_fast_path_is_taken_for_decisions_and_not_for_the_rest():
    ring = R.RowRing(8)
    for r in (_decision(1), _refusal(2), _decision(3)[:5] + (np.zeros((7, 1)),) + _decision(3)[6:]):
        ring.put(r)
    rows, _ = ring.take()
    assert [type(r) for r in rows] == [tuple, R.Slow, R.Slow]


def test_nothing_of_a_decision_is_held_after_put(tmp_path):
    """What is logged is what was decided when it was queued: the caller may reuse or change the
    request's arrays and the reply afterwards (the previous queue held references and logged the
    changed values)."""
    path = str(tmp_path / "a.log")
    log = AuditLog(AuditSettings(path=path, flush_records=10**4, flush_ms=60000), {"test": True})
    rec = _decision(1)
    want = {f: F.pack(v) for f, v in F.from_columns(F.columns([rec], range(1)))[0].items()}  # bytes: before the changes
    log.put(rec)
    rec[5][:] = 42.0
    rec[6][:] = 42.0
    rec[8]["u"][0] = 42.0
    rec[8]["values"]["wall"] = 42.0
    rec[8]["active"].append("speed")
    rec[8]["latency_us"] = 42.0
    log.close()
    (got,) = F.read_log(path).records
    for f in F.FIELDS:
        assert F.pack(got[f]) == want[f], f


def test_a_queued_row_holds_nothing_the_garbage_collector_follows():
    """A queued decision is untracked by the second collection that finds it (its own objects are
    tuples of strings and floats, and bytes: the first collection untracks the inner tuples, the
    second the row); the previous queue kept every reply's dict and lists tracked until the writer
    came, walked by every collection and promoted (a dict in a row would keep it tracked too)."""
    ring = R.RowRing(64)
    for i in range(40):
        ring.put(_decision(i))
    gc.collect()
    gc.collect()
    queued = [r for r in ring._rows if r is not None]
    assert len(queued) == 40
    assert not any(gc.is_tracked(r) for r in queued)
    assert not any(gc.is_tracked(f) for r in queued for f in r)


def test_a_full_ring_drops_and_the_writer_steps_over_the_drops():
    ring = R.RowRing(4)
    assert [ring.put(_decision(i)) for i in range(6)] == [None] * 4 + [R.FULL] * 2
    assert ring.pending() == 6
    rows, lost = ring.take()
    assert [r[3] for r in rows] == [0, 1, 2, 3] and lost == 0
    assert [ring.put(_decision(i)) for i in range(10, 13)] == [None] * 3
    rows, lost = ring.take()
    assert [r[3] for r in rows] == [10, 11, 12] and lost == 0 and ring.holes == {}
    assert ring.pending() == 0


def test_the_writer_stops_at_a_claim_not_yet_published_and_close_counts_it():
    """A thread preempted between its claim and its store: the writer waits for it (order kept);
    at close, a claim never published is counted, not silently skipped."""
    ring = R.RowRing(8)
    ring.put(_decision(0))
    next(ring._claims)  # claimed, never published
    ring.put(_decision(2))
    rows, lost = ring.take()
    assert [r[3] for r in rows] == [0] and lost == 0
    rows, lost = ring.take()
    assert rows == [] and lost == 0
    rows, lost = ring.take(final=True)
    assert [r[3] for r in rows] == [2] and lost == 1


def test_many_threads_lose_nothing_and_keep_each_threads_order():
    """4 deciding threads and a writer at once, the ring wrapping many times and filling up: every
    record is taken exactly once or reported dropped by put, each thread's records in its order."""
    ring = R.RowRing(256)
    per_thread, threads = 3000, 4
    dropped = [0] * threads
    taken: list = []
    stop = threading.Event()

    def decide(j: int):
        for i in range(per_thread):
            rec = _decision(i)
            if ring.put(rec[:2] + (f"t{j}", i) + rec[4:]) is not None:
                dropped[j] += 1

    def write():
        while not stop.is_set():
            taken.extend(ring.take()[0])
        taken.extend(ring.take(final=True)[0])

    writer = threading.Thread(target=write)
    workers = [threading.Thread(target=decide, args=(j,)) for j in range(threads)]
    writer.start()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    stop.set()
    writer.join()
    for j in range(threads):
        seqs = [r[3] for r in taken if r[2] == f"t{j}"]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        assert len(seqs) + dropped[j] == per_thread
    assert ring.pending() == 0 and ring.holes == {}


def test_a_record_that_is_not_one_is_counted_dropped_and_the_rest_written(tmp_path):
    path = str(tmp_path / "b.log")
    log = AuditLog(AuditSettings(path=path, flush_records=10**4, flush_ms=60000), {"test": True})
    log.put(_decision(1))
    log.put(("not", "a", "record"))
    log.close()
    assert log.status()["dropped"] == 1 and "not an audit record" in log.status()["last_error"]
    assert log.status()["records_written"] == 1
    lf = F.read_log(path)
    assert [r["seq"] for r in lf.records] == [1] and lf.dropped == {"record": 1}  # its third entry, as an agent


def test_a_dropped_team_record_is_counted_for_each_member(tmp_path, monkeypatch):
    """A team record lost to a full queue names every member whose decision it held (the next block's
    ``dropped`` map, replay's gap report), not the members' joined names; the total counts one record."""
    from rta_service.service import audit as A

    monkeypatch.setattr(A, "MAX_PENDING", 4)  # a small ring, so a few puts fill it (the writer is not started)
    path = str(tmp_path / "t.log")
    log = AuditLog(AuditSettings(path=path, flush_records=10**4, flush_ms=60000), {"test": True})
    for i in range(1, 5):
        assert log.put(_decision(i)) is None
    team = (F.TEAM, F.OP_TEAM, "c1,c2,c3", 9, 0.0, np.zeros(7), None, 0.05, None, None, None, 1.5e9)
    assert log.put(team) == R.FULL
    log.close()
    assert log.status()["dropped"] == 1 and "audit queue full" in log.status()["last_error"]
    lf = F.read_log(path)
    assert [r["seq"] for r in lf.records] == [1, 2, 3, 4] and lf.dropped == {"c1": 1, "c2": 1, "c3": 1}


def test_a_started_host_freezes_its_start_up_objects_until_it_stops():
    sc = make_scenario()
    host = H.ServiceHost(sc, ServiceConfig(scenario="rta_service.service.demo:make_scenario", filter_kind="demo"))
    before = gc.get_freeze_count()
    host.start()
    try:
        assert gc.get_freeze_count() > before
    finally:
        host.stop()
    assert gc.get_freeze_count() == before == 0
