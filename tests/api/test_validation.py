"""Every class of bad input gets INVALID_ARGUMENT naming the field, and the server keeps serving."""
import grpc
import numpy as np
import pytest

from harness import planner_pb2
from harness.scenes import golden, request, scene_arrays


def good():
    g = golden("tiny")
    return scene_arrays(g, 0)


def mutate(fn):
    ego, hist, img = (a.copy() for a in good())
    r = request(ego, hist, img, k=2, seed=1)
    fn(r)
    return r


CASES = {
    "missing scene": (lambda r: r.ClearField("scene"), "scene"),
    "short ego status": (lambda r: r.scene.ego_status.pop(), "scene.ego_status"),
    "long history": (lambda r: r.scene.history.append(0.0), "scene.history"),
    "nan in ego": (lambda r: r.scene.ego_status.__setitem__(4, float("nan")), "scene.ego_status"),
    "inf in history": (lambda r: r.scene.history.__setitem__(0, float("inf")), "scene.history"),
    "missing image": (lambda r: r.scene.ClearField("image_features"), "scene.image_features"),
    "wrong token count": (lambda r: setattr(r.scene.image_features, "tokens", 3), "scene.image_features"),
    "wrong byte count": (lambda r: setattr(r.scene.image_features, "data", r.scene.image_features.data[:-4]),
                         "scene.image_features.data"),
    "unspecified dtype": (lambda r: setattr(r.scene.image_features, "dtype", 0), "scene.image_features.dtype"),
    "nan in image": (lambda r: setattr(r.scene.image_features, "data",
                                       np.full(len(r.scene.image_features.data) // 4, np.nan, "<f4").tobytes()),
                     "scene.image_features.data"),
    "negative weight": (lambda r: r.preference.CopyFrom(planner_pb2.Preference(
        weights=planner_pb2.Weights(nc=-0.1, dac=0.5, ep=0.2, ttc=0.2, c=0.2))), "preference.weights"),
    "zero weights": (lambda r: r.preference.CopyFrom(planner_pb2.Preference(weights=planner_pb2.Weights())),
                     "preference.weights"),
    "unknown preset": (lambda r: r.preference.CopyFrom(planner_pb2.Preference(preset=99)), "preference.preset"),
    "K too large": (lambda r: setattr(r, "iterations", 5), "iterations"),
    "M above N": (lambda r: setattr(r, "guidance", 1000), "guidance"),
}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_request_is_refused_naming_the_field(server, name):
    fn, field = CASES[name]
    with pytest.raises(grpc.RpcError) as e:
        server.planner.Plan(mutate(fn))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
    assert field in e.value.details(), e.value.details()
    # ... and the next good request is served.
    ego, hist, img = good()
    assert len(server.planner.Plan(request(ego, hist, img, k=1)).trajectory.poses) > 0


def test_oversized_message_is_refused():
    from harness import Server
    s = Server("--max-message-bytes", "4096")
    try:
        ego, hist, img = good()
        with pytest.raises(grpc.RpcError) as e:
            s.planner.Plan(request(ego, hist, np.tile(img, (40, 1))[: img.shape[0] * 40]))
        # tonic's codec answers an over-limit message with OUT_OF_RANGE (grpc-core uses
        # RESOURCE_EXHAUSTED); either way the message names the limit.
        assert e.value.code() == grpc.StatusCode.OUT_OF_RANGE, e.value
        assert "message length too large" in e.value.details()
        assert s.proc.poll() is None
    finally:
        s.stop()


def test_bad_scene_in_a_stream_does_not_disturb_its_neighbours(server):
    ego, hist, img = good()
    reqs = [request(ego, hist, img, k=2, seed=i, request_id=f"g{i}") for i in range(6)]
    reqs.insert(3, mutate(lambda r: (setattr(r, "request_id", "bad"), setattr(r, "iterations", 9))))
    got = list(server.planner.PlanStream(iter(reqs)))
    errors = [x.error for x in got if x.HasField("error")]
    oks = [x.response for x in got if x.HasField("response")]
    assert [e.request_id for e in errors] == ["bad"] and len(oks) == 6
