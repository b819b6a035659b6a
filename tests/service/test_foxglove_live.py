"""``server.foxglove_port``: live sessions over a real Foxglove WebSocket server (foxglove-sdk),
read by a real WebSocket client speaking the Foxglove protocol: a session's first frame
advertises its topics; a subscription to its depth gets each later frame's 32FC1 depth, the
same bytes the runtime computed (NaN where invalid), stamped with the frame's timestamp."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from service.client import RideClient
from service.grpc_server import ServerSettings, serve

websockets_sync = pytest.importorskip("websockets.sync.client", reason="the websockets package (test extra)")
TOPICS = ("depth", "calibration", "camera_pose", "anchors")


@pytest.fixture(scope="module")
def server(runtime):
    srv = serve(runtime, port=0, settings=ServerSettings(max_sessions=2, warmup=False, foxglove_port=0))
    yield srv
    srv.stop(grace_s=1)


def _json_messages(ws, op: str, timeout: float = 10.0) -> dict:
    while True:
        msg = ws.recv(timeout=timeout)
        if isinstance(msg, str) and json.loads(msg).get("op") == op:
            return json.loads(msg)


def test_live_session_topics_and_depth(server, seq, frames, reference):
    assert server.foxglove is not None and server.foxglove.port > 0
    url = f"ws://127.0.0.1:{server.foxglove.port}"
    with websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        _json_messages(ws, "serverInfo")
        cam = seq.camera
        with RideClient(f"127.0.0.1:{server.port}") as c:
            sid = c.create_session("room", cam.K, cam.width, cam.height).session_id
            c.process_frame(sid, frames[0])
            channels = {}
            while len(channels) < len(TOPICS):
                for ch in _json_messages(ws, "advertise")["channels"]:
                    if ch["topic"].startswith(f"/ride/{sid}/"):
                        channels[ch["topic"].rsplit("/", 1)[1]] = ch
            assert set(channels) == set(TOPICS)
            assert channels["depth"]["schemaName"] == "foxglove.RawImage"
            assert channels["camera_pose"]["schemaName"] == "foxglove.PoseInFrame"
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": channels["depth"]["id"]}]}))
            # once the subscription is in place, the next frame's depth comes as a binary message
            for k in range(1, 4):
                f = frames[k]
                c.process_frame(sid, f)
                while True:
                    msg = ws.recv(timeout=10)
                    if isinstance(msg, bytes) and msg[0] == 1 and struct.unpack_from("<I", msg, 1)[0] == 7:
                        break
                log_time = struct.unpack_from("<Q", msg, 5)[0]
                if log_time == f.timestamp_ns:
                    break
            else:
                pytest.fail("no depth message for a frame after subscribing")
            payload, ref = msg[13:], reference[k]
            want = np.where(ref.valid, ref.depth, np.float32(np.nan)).astype("<f4").tobytes()
            assert want in payload  # the 32FC1 bytes inside the RawImage message
            c.close_session(sid)
