"""ride_client.route without a network: the window, the buffer of kept frames trimmed by
durable_frames, what a resume re-sends, and duplicates dropped."""

from __future__ import annotations

import random

import pytest

from ride_client.errors import ProtocolError
from ride_client.route import Route, backoff_s


def send_all(route: Route) -> list[int]:
    out = []
    while (k := route.next_send()) is not None:
        out.append(k.index)
    return out


def answer(route: Route, index: int, durable: int, sha: str | None = None, replayed: bool = False) -> bool:
    return route.on_result(index, sha or f"sha{index}", durable, replayed)


def test_window_bounds_frames_in_flight():
    r = Route(window=3)
    for n in range(5):
        r.add(f"f{n}")
    assert send_all(r) == [0, 1, 2] and r.in_flight == 3 and not r.wants_frame
    assert answer(r, 0, 1)
    assert r.in_flight == 2 and send_all(r) == [3] and send_all(r) == []
    for i in (1, 2, 3):
        assert answer(r, i, i + 1)
    assert send_all(r) == [4] and answer(r, 4, 5)
    assert r.done and r.frames_sent == 5 and r.resends == 0 and r.wants_frame


def test_buffer_keeps_frames_until_durable_and_answered():
    r = Route(window=4)
    for n in range(4):
        r.add(n)
    send_all(r)
    assert r.kept == [0, 1, 2, 3]
    answer(r, 0, 0)  # a redis store one frame behind: nothing durable yet
    assert r.kept == [0, 1, 2, 3]
    answer(r, 1, 1)
    assert r.kept == [1, 2, 3]
    answer(r, 2, 2)
    assert r.kept == [2, 3]
    answer(r, 3, 4)  # the memory store: index + 1
    assert r.kept == [] and r.durable == 4


def test_durable_beyond_results_keeps_unanswered_frames():
    """A frame is let go of only once durable AND answered: its result may still be needed."""
    r = Route(window=4)
    for n in range(3):
        r.add(n)
    send_all(r)
    answer(r, 0, 3)  # the store already holds frames 1 and 2 (possible with a later writer)
    assert r.kept == [1, 2]


def test_resume_resends_unanswered_and_unprocessed_frames_in_order():
    r = Route(window=4)
    for n in range(6):
        r.add(n)
    send_all(r)  # 0..3 in flight
    answer(r, 0, 0)
    answer(r, 1, 1)  # delivered 0, 1; durable 1 → kept 1..5
    r.stream_lost()
    # the server's state holds 3 frames: 2 was processed but its answer lost; 3 never ran
    assert r.resume(3) == [2, 3, 4, 5]
    assert send_all(r) == [2, 3, 4, 5] and r.resends == 2 and r.frames_sent == 8
    assert answer(r, 2, 3, replayed=True) and r.replayed == 1
    for i in (3, 4, 5):
        assert answer(r, i, i + 1)
    assert r.done and r.delivered == 6 and r.duplicates == 0


def test_resume_behind_results_resends_answered_frames_and_drops_duplicates():
    """A new replica whose state (from the store) is behind what the old one answered: the
    answered frames from P on are sent again and their second answers dropped."""
    r = Route(window=8)
    for n in range(5):
        r.add(n)
    send_all(r)
    for i in range(4):
        answer(r, i, i)  # durable one behind: 0..2 durable, results 0..3
    assert r.kept == [3, 4]
    r.stream_lost()
    assert r.resume(3) == [3, 4]
    send_all(r)
    assert not answer(r, 3, 4, sha="sha3")  # duplicate, same depth
    assert r.duplicates == 1 and r.mismatches == 0
    assert answer(r, 4, 5)
    assert r.done


def test_duplicate_with_other_depth_is_counted():
    r = Route(window=2)
    r.add(0)
    r.add(1)
    send_all(r)
    answer(r, 0, 0)
    r.stream_lost()
    assert r.resume(0) == [0, 1]
    send_all(r)
    assert not answer(r, 0, 1, sha="different")
    assert r.mismatches == 1


def test_resume_with_nothing_to_resend_goes_on_with_new_frames():
    r = Route(window=2)
    r.add(0)
    send_all(r)
    answer(r, 0, 1)
    r.stream_lost()
    assert r.resume(1) == []
    assert r.wants_frame and r.add(1) == 1 and send_all(r) == [1]


def test_resume_window_applies_to_resends():
    r = Route(window=2)
    for n in range(5):
        r.add(n)
    send_all(r)
    r.stream_lost()
    assert r.resume(0) == [0, 1, 2, 3, 4]
    assert send_all(r) == [0, 1]
    answer(r, 0, 1)
    assert send_all(r) == [2]


def test_contract_violations_raise():
    r = Route(window=2)
    r.add(0)
    r.add(1)
    send_all(r)
    with pytest.raises(ProtocolError, match="expected 0"):
        answer(r, 1, 0)
    answer(r, 0, 1)
    answer(r, 1, 2)
    with pytest.raises(ProtocolError, match="no frame is in flight"):
        answer(r, 2, 2)
    with pytest.raises(ProtocolError, match="sent only 2"):
        r.resume(3)
    with pytest.raises(ProtocolError, match="cannot be re-sent"):
        r.resume(1)  # frames 0, 1 were let go of as durable
    with pytest.raises(ValueError):
        Route(window=0)


def test_first_index_continues_a_session():
    r = Route(window=2, first_index=7)
    assert r.add("x") == 7 and send_all(r) == [7] and answer(r, 7, 8) and r.done


def test_backoff_is_jittered_exponential_or_the_servers_hint():
    rng = random.Random(0)
    d = [backoff_s(a, initial_s=0.1, max_s=1.0, rng=rng) for a in range(6)]
    assert 0.05 <= d[0] <= 0.1 and 0.1 <= d[1] <= 0.2 and all(0.5 <= x <= 1.0 for x in d[4:])
    assert all(2.0 <= backoff_s(a, 2000, rng=rng) <= 2.5 for a in range(4))
