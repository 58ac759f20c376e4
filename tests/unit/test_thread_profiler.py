"""CUSHION_PROFILE's profiler: every Python thread started after it is profiled, and the report names their work."""

from __future__ import annotations

import threading

from services.runtime.bus import ThreadProfiler


def _busy_in_a_thread() -> int:
    return sum(i * i for i in range(200_000))


def test_threads_started_after_it_are_profiled(tmp_path):
    out = tmp_path / "svc.prof.txt"
    prof = ThreadProfiler(out)
    t = threading.Thread(target=_busy_in_a_thread, name="worker")
    t.start()
    t.join()
    prof.stop()
    text = out.read_text()
    assert "_busy_in_a_thread" in text  # the worker's function, though it ran on another thread
    assert "process CPU" in text and "CPU s per OS thread" in text
    assert threading.getprofile() is None  # stop() leaves new threads alone again
