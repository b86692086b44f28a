"""agent.heap: the start-up collection, then the survivors frozen out of later collections."""

from __future__ import annotations

import gc
import weakref

import pytest

from agent.heap import settle_heap


class _Node:
    def __init__(self):
        self.other = None


def _cycle() -> weakref.ref:
    a, b = _Node(), _Node()
    a.other, b.other = b, a  # unreachable once we return: only the cyclic collector frees it
    return weakref.ref(a)


@pytest.fixture
def thawed():
    gc.unfreeze()
    yield
    gc.unfreeze()  # give the test process its heap back


def _tracked(obj) -> bool:
    return any(o is obj for o in gc.get_objects())  # frozen objects are not listed


def test_garbage_is_collected_first_and_the_survivors_are_frozen(thawed):
    dead = _cycle()
    alive = _Node()
    assert dead() is not None and _tracked(alive)
    out = settle_heap()
    assert dead() is None  # collected, not frozen for ever
    assert out.collected >= 2  # the two nodes of the cycle (their __dict__s count too)
    assert not _tracked(alive)  # skipped by every later collection
    assert out.frozen == gc.get_freeze_count() > 0
    assert out.as_record()["gc_frozen"] == out.frozen and out.collect_cpu_ms >= 0.0


def test_objects_made_afterwards_are_still_collected(thawed):
    settle_heap()
    later = _Node()
    assert _tracked(later)
    dead = _cycle()
    gc.collect()
    assert dead() is None  # collection is not disabled
    frozen = gc.get_freeze_count()
    settle_heap()  # a second call freezes what was made in between
    assert gc.get_freeze_count() > frozen and not _tracked(later)
