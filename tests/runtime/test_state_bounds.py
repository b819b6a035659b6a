"""Forged snapshot bytes are refused before anything is inflated or allocated
(``SessionState.from_bytes``): crafted header fields, frame sizes over the limit, unknown members,
npy headers that claim more than their data, and bodies that would inflate far past the state
size a session of that frame size can hold."""

from __future__ import annotations

import io
import json
import tracemalloc
import zipfile

import numpy as np
import pytest

from ride.errors import InvalidInputError
from ride.runtime.pipeline import Runtime
from ride.runtime.state import MAX_HEADER_BYTES, STATE_SLACK_BYTES, SessionState
from ride.validation import MAX_IMAGE_SIDE_PX


@pytest.fixture(scope="module")
def snapshot() -> bytes:
    """A real state's bytes: a runtime without maps (frames bring anchors), 64×48 frames."""
    rt = Runtime({}, prior="simulated")
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    return rt.new_session(None, K, 64, 48).to_bytes()


def _members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {n: z.read(n) for n in z.namelist()}


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in members.items():
            z.writestr(n, b)
    return buf.getvalue()


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def _with_header(data: bytes, **changes) -> bytes:
    m = _members(data)
    header = json.loads(np.load(io.BytesIO(m["header.npy"])).tobytes()) | changes
    m["header.npy"] = _npy(np.frombuffer(json.dumps(header).encode(), np.uint8))
    return _zip(m)


def test_the_real_snapshot_round_trips(snapshot):
    assert SessionState.from_bytes(snapshot).to_bytes() == snapshot


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"last_timestamp_ns": "12"}, "last_timestamp_ns"),
        ({"last_timestamp_ns": 2**70}, "last_timestamp_ns"),
        ({"frame_index": -5}, "frame_index"),
        ({"map_id": ["a"]}, "map_id"),
        ({"map_id": "m" * 9000}, "map_id"),
        ({"width": 100_000, "height": 100_000}, f"16..{MAX_IMAGE_SIDE_PX}"),
        ({"width": 2**33}, f"16..{MAX_IMAGE_SIDE_PX}"),
        ({"width": "64"}, f"16..{MAX_IMAGE_SIDE_PX}"),
    ],
)
def test_forged_header_fields_are_refused_by_name(snapshot, changes, match):
    with pytest.raises(InvalidInputError, match=match) as e:
        SessionState.from_bytes(_with_header(snapshot, **changes))
    assert len(str(e.value)) < 400  # client input is quoted truncated, never whole


def test_unknown_members_are_refused_without_being_inflated(snapshot):
    m = _members(snapshot)
    with pytest.raises(InvalidInputError, match="unknown members .*'payload'"):
        SessionState.from_bytes(_zip(m | {"payload.npy": _npy(np.zeros(10, np.uint8))}))
    with pytest.raises(InvalidInputError, match="unknown members"):
        SessionState.from_bytes(_zip(m | {"notes.txt": b"hello"}))


def test_an_npy_header_claiming_more_than_its_data_is_refused(snapshot):
    """A member whose npy header claims 2^40 float32 elements in a few bytes: refused from the
    header, never allocated (no MemoryError)."""
    m = _members(snapshot)
    fake = io.BytesIO()
    np.lib.format.write_array_header_1_0(fake, {"descr": "<f4", "fortran_order": False, "shape": (2**40,)})
    with pytest.raises(InvalidInputError, match=r"declares float32 \(1099511627776,\)"):
        SessionState.from_bytes(_zip(m | {"prev_image.npy": fake.getvalue() + b"\0" * 64}))
    obj = io.BytesIO()
    np.lib.format.write_array_header_1_0(obj, {"descr": "|O", "fortran_order": False, "shape": (1,)})
    with pytest.raises(InvalidInputError, match="Python objects"):
        SessionState.from_bytes(_zip(m | {"prev_image.npy": obj.getvalue() + b"\0" * 8}))


def test_a_body_that_inflates_past_the_state_bound_is_refused_before_inflating(snapshot):
    """512 MiB of zeros deflate to about 0.5 MiB: a 64×48 session holds at most 64·48 +
    STATE_SLACK_BYTES, so the declared sizes refuse it, and refusing allocates next to nothing."""
    m = _members(snapshot)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for n, b in m.items():
            z.writestr(n, b)
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "|u1", "fortran_order": False, "shape": (512 * 2**20,)})
        with z.open("prev_image.npy", "w", force_zip64=True) as f:
            f.write(header.getvalue())
            chunk = bytes(2**24)
            for _ in range(32):
                f.write(chunk)
    data = buf.getvalue()
    assert len(data) < 4 * 2**20 and 64 * 48 + STATE_SLACK_BYTES < 512 * 2**20
    tracemalloc.start()
    try:
        with pytest.raises(InvalidInputError, match="declare .* bytes of arrays; a 64x48 session holds at most"):
            SessionState.from_bytes(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, peak  # the body and the zip index, not its 512 MiB


def test_a_header_over_its_bound_is_refused(snapshot):
    m = _members(snapshot)
    big = _npy(np.frombuffer(json.dumps({"pad": "x" * (MAX_HEADER_BYTES + 10)}).encode(), np.uint8))
    with pytest.raises(InvalidInputError, match=f"no header of at most {MAX_HEADER_BYTES}"):
        SessionState.from_bytes(_zip(m | {"header.npy": big}))


def test_restore_refuses_arrays_this_runtime_cannot_continue():
    """A previous image or calibrator state of other shapes than the runtime's would make every
    later frame fail: ``Runtime.restore`` refuses them before a session exists."""
    from dataclasses import replace

    rt = Runtime({}, prior="simulated")
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    state = rt.new_session(None, K, 64, 48)
    Wc, Hc = rt.working_size
    ok = replace(state, prev_image=np.zeros((Hc, Wc, 3), np.uint8))
    assert rt.restore(ok.to_bytes()).prev_image.shape == (Hc, Wc, 3)
    with pytest.raises(InvalidInputError, match=r"prev_image is uint8 \(10, 10, 3\)"):
        rt.restore(replace(state, prev_image=np.zeros((10, 10, 3), np.uint8)).to_bytes())
    c = state.calibrator
    small = replace(
        c, hidden=np.zeros((1, c.hidden.shape[1], 2, 2), np.float32), depth_prev=np.zeros((1, 2, 2, 2), np.float32)
    )
    with pytest.raises(InvalidInputError, match="calibrator arrays are .* needs"):
        rt.restore(replace(state, calibrator=small).to_bytes())


def test_a_timestamp_outside_int64_is_refused_and_the_session_unharmed():
    from ride.runtime.pipeline import QueryFrame

    rt = Runtime({}, prior="simulated")
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    state = rt.new_session(None, K, 64, 48)
    frame = QueryFrame(np.zeros((48, 64, 3), np.uint8), np.eye(4), 2**70)
    with pytest.raises(InvalidInputError, match="timestamp_ns 1180591620717411303424 is outside int64"):
        rt.step(frame, state)
    assert state.last_timestamp_ns is None and state.frame_index == 0
