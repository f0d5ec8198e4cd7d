"""The ik's command inbox: a goal burst never loses the latest goal, a stop is never lost, order is kept."""

import threading

from cobotguard.interface.inbox import CommandInbox


def drain(box):
    out = []
    while (item := box.get(timeout=0.0)) is not None:
        out.append(item)
    return out


def test_a_burst_of_goals_coalesces_to_the_latest():
    box = CommandInbox(maxlen=4)
    for i in range(2000):
        box.put("goal", str(i).encode())
    assert drain(box) == [("goal", b"1999")] and box.coalesced == 1999


def test_order_is_kept_and_goals_around_other_commands_survive():
    box = CommandInbox(maxlen=8)
    for item in (("goal", b"a"), ("mode", b"m"), ("goal", b"b"), ("goal", b"c"), ("stop", b"")):
        box.put(*item)
    assert drain(box) == [("goal", b"a"), ("mode", b"m"), ("goal", b"c"), ("stop", b"")]


def test_when_full_the_oldest_goal_then_mode_or_tool_goes_never_a_stop():
    box = CommandInbox(maxlen=3)
    box.put("goal", b"g1")
    box.put("tool", b"t1")
    box.put("stop", b"")
    box.put("mode", b"m1")  # full: the oldest goal makes room
    assert [n for n, _ in list(box._q)] == ["tool", "stop", "mode"]
    box.put("stop", b"")  # full: the oldest mode/tool makes room, never a stop
    assert [n for n, _ in list(box._q)] == ["stop", "mode", "stop"]
    box.put("goal", b"g2")
    assert drain(box)[-1] == ("goal", b"g2") and box.dropped == 3


def test_get_waits_for_a_put_from_another_thread():
    box = CommandInbox()
    threading.Timer(0.05, lambda: box.put("stop", b"")).start()
    assert box.get(timeout=2.0) == ("stop", b"")
    assert box.get(timeout=0.01) is None
