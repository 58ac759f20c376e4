"""LatestMailbox: the newest item reaches the worker; replaced items are reported dropped."""

import threading

from services.runtime.bus import LatestMailbox


def test_newest_item_wins_and_replacements_are_reported():
    gate, seen, done = threading.Event(), [], threading.Event()

    def handler(item):
        gate.wait(5.0)  # hold the worker so puts pile up behind it
        seen.append(item)
        if item == "last":
            done.set()

    box = LatestMailbox(handler, "test")
    assert box.put("first") is False
    drops = [box.put(x) for x in ("a", "b", "last")]
    gate.set()
    assert done.wait(5.0)
    box.stop()
    # The worker may or may not have taken "first" before "a" arrived; everything between is dropped.
    assert seen[-1] == "last" and "b" not in seen
    assert drops[1:] == [True, True]
