"""The recorder's inbox (``record.inbox.ByteBoundedInbox``): bounded in samples and in bytes, in order, the room
given back as the writer takes samples, and a blocked writer never blocks the callback."""

import threading
import time

import pytest
from cobotguard.record.inbox import ByteBoundedInbox


def _item(i: int, n: int) -> tuple[str, bytes, int]:
    return (f"k/{i}", bytes(n), i)


def test_either_bound_refuses_and_the_writer_gives_the_room_back():
    box = ByteBoundedInbox(max_items=4, max_bytes=1000)
    assert all(box.put_nowait(_item(i, 300)) for i in range(3))
    assert not box.put_nowait(_item(3, 300))  # 1200 bytes > 1000, though only 3 of 4 samples
    assert box.put_nowait(_item(4, 100)) and len(box) == 4 and box.bytes == 1000
    assert not box.put_nowait(_item(5, 0))  # 5 samples > 4, though no more bytes
    assert box.get_nowait()[2] == 0 and box.bytes == 700  # oldest first, its bytes given back
    assert box.put_nowait(_item(6, 300))
    assert [box.get_nowait()[2] for _ in range(4)] == [1, 2, 4, 6]
    assert box.get_nowait() is None and box.bytes == 0


def test_a_sample_larger_than_the_byte_bound_is_refused_even_when_empty():
    box = ByteBoundedInbox(max_items=10, max_bytes=1000)
    assert not box.put_nowait(_item(0, 1001)) and len(box) == 0
    with pytest.raises(ValueError, match=">= 1"):
        ByteBoundedInbox(0, 10)


def test_the_writer_waits_and_the_callback_never_does():
    box = ByteBoundedInbox(max_items=2, max_bytes=10_000)
    got = []
    t = threading.Thread(target=lambda: got.append(box.get(timeout_s=5.0)))
    t.start()
    time.sleep(0.05)
    t0 = time.perf_counter()
    assert box.put_nowait(_item(7, 10))
    t.join(2.0)
    assert got and got[0][2] == 7
    assert box.get(timeout_s=0.05) is None  # times out empty
    for i in range(2):
        box.put_nowait(_item(i, 10))
    assert not box.put_nowait(_item(9, 10)) and time.perf_counter() - t0 < 1.0  # full: refused at once
