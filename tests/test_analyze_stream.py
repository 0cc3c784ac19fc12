"""`analyze` of a large log reads it in chunks (io.stream_read) through the same engine: the
same verdicts as the whole-file path, bad time reported with its line, progress reported."""

from __future__ import annotations

from pathlib import Path

import pytest

import pneudiag.io.stream_read as sr
from pneudiag.analysis import Analyzer
from pneudiag.engine.rules import load_rules
from pneudiag.model.params import Rig

SAMPLES = Path(__file__).resolve().parents[1] / "sample_logs"


@pytest.fixture
def analyzer():
    return Analyzer(Rig(), load_rules(), keep_traces=False)


def _verdicts(results):
    return [(r.actuator, r.status, r.error, [(f.label, f.onset_s, f.detected_s, f.magnitude, f.confidence) for f in r.faults],
             r.samples, r.masked_reasons) for r in results]


@pytest.mark.parametrize("name", ["valve_null_shift.csv", "platform_axis3_gain_loss.parquet"])
def test_chunked_reading_gives_the_whole_file_verdicts(analyzer, monkeypatch, name):
    path = SAMPLES / name
    whole = analyzer.analyze_file(path)
    monkeypatch.setattr(sr, "STREAM_MIN_BYTES", 0)
    monkeypatch.setattr(sr, "CSV_BLOCK_BYTES", 1 << 15)  # many chunks
    monkeypatch.setattr(sr, "PARQUET_BATCH_ROWS", 500)
    seen = []
    chunked = analyzer.analyze_file(path, lambda done, total: seen.append((done, total)))
    assert _verdicts(chunked) == _verdicts(whole)
    assert any(r.status == "faulty" for r in chunked)
    assert len(seen) > 3 and seen[-1][0] == seen[-1][1]  # progress reached the end
    assert all("read in chunks" in r.notes[-1] for r in chunked)


def test_time_going_back_in_a_later_chunk_is_an_error_with_its_line(analyzer, monkeypatch, tmp_path):
    rows = [f"{k * 1e-3:.3f},{100 + k * 1e-3:.4f}" for k in range(5000)]
    rows[4000] = "0.5,100"  # back in time
    path = tmp_path / "back.csv"
    path.write_text("# actuator: a\ntime[s],position[mm]\n" + "\n".join(rows) + "\n")
    monkeypatch.setattr(sr, "STREAM_MIN_BYTES", 0)
    monkeypatch.setattr(sr, "CSV_BLOCK_BYTES", 1 << 12)
    (res,) = analyzer.analyze_file(path)
    assert res.status == "error" and "time not strictly increasing" in res.error and "line 4003" in res.error  # line 1 metadata, 2 header, row k at k + 3


def test_read_ahead_gives_the_same_chunks_and_raises_where_the_plain_reader_does(monkeypatch, tmp_path):
    import threading

    import numpy as np

    monkeypatch.setattr(sr, "STREAM_MIN_BYTES", 0)
    monkeypatch.setattr(sr, "CSV_BLOCK_BYTES", 1 << 12)
    rows = [f"{k * 1e-3:.3f},{100 + k * 1e-3:.4f}" for k in range(5000)]
    good = tmp_path / "good.csv"
    good.write_text("# actuator: a\ntime[s],position[mm]\n" + "\n".join(rows) + "\n")
    plain = list(sr.open_chunked(good, None).chunks(prefetch=False))
    ahead = list(sr.open_chunked(good, None).chunks())
    assert len(plain) == len(ahead) > 5
    for (t1, p1, d1), (t2, p2, d2) in zip(plain, ahead):
        assert d1 == d2 and np.array_equal(t1, t2) and np.array_equal(p1["a"]["position"], p2["a"]["position"])
    rows[4000] = "0.5,100"
    bad = tmp_path / "bad.csv"
    bad.write_text("# actuator: a\ntime[s],position[mm]\n" + "\n".join(rows) + "\n")
    with pytest.raises(sr.LogError, match="line 4003"):
        for _ in sr.open_chunked(bad, None).chunks():
            pass
    # A consumer that stops early leaves no reading thread behind.
    it = sr.open_chunked(good, None).chunks()
    next(it)
    it.close()
    assert not any(th.name == "pneudiag-read-ahead" and th.is_alive() for th in threading.enumerate())
