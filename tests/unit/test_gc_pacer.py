"""The runtime's garbage-collector pacing: frozen start-up, no automatic collection, the
due generation collected when the output loop asks, and everything undone at the end."""

from __future__ import annotations

import gc
import weakref

from firmware_host.runtime import GcPacer


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def _cycle() -> weakref.ref[_Node]:
    a, b = _Node(), _Node()
    a.other, b.other = b, a  # only the collector frees this
    return weakref.ref(a)


def test_collection_happens_only_when_stepped_and_frees_cycles() -> None:
    was_enabled = gc.isenabled()
    pacer = GcPacer()
    pacer.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        ref = _cycle()
        # Allocations kept alive: the young generation is due, but nothing collects it.
        kept = [_Node() for _ in range(2 * gc.get_threshold()[0])]
        assert ref() is not None
        pacer.step()
        assert ref() is None
        assert sum(pacer.collections) == 1 and pacer.pause.count == 1
        assert len(kept) > 0
        pacer.step()  # nothing due right after a collection
        assert sum(pacer.collections) == 1
    finally:
        pacer.stop()
    assert gc.isenabled() == was_enabled and gc.get_freeze_count() == 0
