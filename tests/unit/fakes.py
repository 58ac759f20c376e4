"""Test doubles of the bus `Node` for node-level unit tests (no zenoh): what a node published, subscribed,
logged and rejected."""

from __future__ import annotations


class FakePub:
    def __init__(self):
        self.sent = []

    def put(self, msg):
        self.sent.append(msg)
        return msg


class FakeNode:
    def __init__(self):
        self.pubs: dict[str, FakePub] = {}
        self.subs: dict[str, object] = {}
        self.extra: dict[str, float] = {}
        self.events: list[str] = []
        self.rejected: list[str] = []
        self.stale_events = 0

    def publisher(self, rel):
        return self.pubs.setdefault(rel, FakePub())

    def subscribe(self, rel, cb, tp=None):
        self.subs[rel] = cb

    def event(self, text, level=30):
        self.events.append(text)

    def reject(self, rel, reason):
        self.rejected.append(f"{rel}: {reason}")
