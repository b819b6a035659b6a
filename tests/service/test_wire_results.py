"""service.wire and service.http_models carry what a frame result says about itself: the queue
wait beside the stage timings, whether the frame was relocalized, where its pose came from and
the CPU time per stage; a message from a server that predates those fields still decodes."""

from __future__ import annotations

from dataclasses import replace

from ride_client._gen import ride_pb2 as pb
from service.http_models import FrameResultOut, result_json
from service.sessions import FrameOutcome, SessionOptions
from service.wire import outcome_to_proto, result_from_proto


def _outcome(ref, **fields) -> FrameOutcome:
    return FrameOutcome(replace(ref, **fields), 2, SessionOptions(), queue_ms=12.5, compute_ms=80.0)


def test_new_fields_round_trip_over_protobuf(reference, same):
    ref = reference[1]
    for relocalized, source in ((True, "reloc"), (False, "track"), (False, "given"), (False, "coarse")):
        o = _outcome(ref, relocalized=relocalized, pose_source=source, cpu_ms={"match": 3.25, "total": 9.5})
        msg = pb.FrameResult.FromString(outcome_to_proto(o).SerializeToString())
        r = result_from_proto(msg)
        same(r, ref)
        assert r.relocalized is relocalized and r.pose_source == source
        assert r.cpu_ms == {"match": 3.25, "total": 9.5}
        assert r.timings_ms == {**ref.timings_ms, "queue": 12.5} and r.dropped_before == 2


def test_a_result_from_an_older_server_decodes_with_the_fields_unknown(reference):
    msg = outcome_to_proto(_outcome(reference[0], cpu_ms={"total": 1.0}))
    for name in ("relocalized", "pose_source", "cpu_ms"):
        msg.ClearField(name)
    del msg.timings_ms["queue"]
    r = result_from_proto(pb.FrameResult.FromString(msg.SerializeToString()))
    assert r.relocalized is None and r.pose_source is None and r.cpu_ms == {}
    assert "queue" not in r.timings_ms and r.timings_ms["total"] == reference[0].timings_ms["total"]


def test_http_result_json_carries_the_new_fields(reference):
    o = _outcome(reference[0], relocalized=False, pose_source="track", cpu_ms={"total": 7.0})
    js = result_json(o, None, "packbits")
    assert js["relocalized"] is False and js["pose_source"] == "track" and js["cpu_ms"] == {"total": 7.0}
    assert js["timings_ms"]["queue"] == 12.5 and js["timings_ms"]["total"] == reference[0].timings_ms["total"]
    FrameResultOut.model_validate(js)  # the OpenAPI shape describes it
