"""--record DIR: every admitted request and its answer as MCAP (protobuf, descriptors embedded),
decodable by standard readers at every --record-compression; Foxglove SceneUpdate pictures;
rotation; drops counted."""
import concurrent.futures as cf
import json
import time

import numpy as np
import pytest

from harness.paths import ARTIFACTS, ROOT
from harness import Server, planner_pb2 as pb
from harness import recording as rh


from harness.scenes import golden, request, scene_arrays
from harness.scenes import request as make_request   # `request` is pytest's in the parametrized fixture


# --record-compression as given (None: the flag left out, zstd by default) and the chunk
# records' `compression` field it must give ("" is uncompressed).
COMPRESSIONS = [(None, "zstd"), ("lz4", "lz4"), ("none", "")]


@pytest.fixture(scope="module", params=COMPRESSIONS, ids=lambda p: p[0] or "default")
def recorded(request, tmp_path_factory):
    """A server recording to a folder with small files, the answers it gave, and the window."""
    flag, compression = request.param
    d = tmp_path_factory.mktemp("rec")
    s = Server("--record", d, "--record-max-bytes", "30000",
               *(["--record-compression", flag] if flag else []))
    g = golden("tiny")
    sent = []
    t0 = time.time_ns()
    for i in range(12):
        ego, hist, img = scene_arrays(g, i % 3)
        kw = [dict(preset=pb.PRESET_AGGRESSIVE), dict(weights=[0.3, 0.1, 0.2, 0.3, 0.1]), {}][i % 3]
        req = make_request(ego, hist, img, k=1 + i % 4, seed=100 + i, request_id=f"r{i}", **kw)
        req.return_candidates = i % 2 == 0
        sent.append((req, s.planner.Plan(req)))
    # KServe, recorded as the native equivalent.
    import tritonclient.grpc as tc
    kc = tc.InferenceServerClient(s.addr)
    ego, hist, img = scene_arrays(g, 1)
    inputs = []
    for name, arr, dt in [("ego_status", ego[None], "FP32"), ("history", hist[None], "FP32"),
                          ("image_features", img[None], "FP32"),
                          ("preference", np.array([[0.17, 0.31, 0.23, 0.11, 0.29]], np.float32), "FP32"),
                          ("iterations", np.array([3], np.int32), "INT32"), ("seed", np.array([9], np.uint64), "UINT64")]:
        t = tc.InferInput(name, list(arr.shape), dt)
        t.set_data_from_numpy(arr)
        inputs.append(t)
    kres = kc.infer("evadrive", inputs, request_id="kserve-1")
    t1 = time.time_ns()
    # The writer thread counts a record once written, a moment after the answer went out.
    deadline = time.time() + 10
    while (recorded_metric := s.metric("evadrive_recorded_total")) < len(sent) + 1 and time.time() < deadline:
        time.sleep(0.05)
    assert s.stop() == 0, s.logs()
    msgs, meta = rh.read(d)
    return dict(dir=d, sent=sent, kserve=(kres, img), msgs=msgs, meta=meta, window=(t0, t1),
                recorded_metric=recorded_metric, compression=compression)


def test_chunks_are_compressed_as_asked(recorded):
    """Every chunk record says the compression asked for (zstd when the flag is left out), and
    the summary's chunk indexes agree; compressed chunks are smaller than their contents."""
    from mcap.reader import make_reader
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    want = recorded["compression"]
    packed = unpacked = 0
    for f in rh.files(recorded["dir"]):
        with open(f, "rb") as fh:
            chunks = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]
        with open(f, "rb") as fh:
            assert list(StreamReader(fh, validate_crcs=True).records)   # decompresses, checks CRCs
        assert chunks and {c.compression for c in chunks} == {want}, (f, {c.compression for c in chunks})
        packed += sum(len(c.data) for c in chunks)
        unpacked += sum(c.uncompressed_size for c in chunks)
        with open(f, "rb") as fh:
            assert {c.compression for c in make_reader(fh).get_summary().chunk_indexes} == {want}
    if want:
        assert packed < 0.8 * unpacked, (packed, unpacked)
    else:
        assert packed == unpacked


def test_every_request_and_answer_is_recorded_and_decodes(recorded):
    msgs, sent = recorded["msgs"], recorded["sent"]
    reqs = rh.by_sequence(msgs, "/evadrive/request")
    resps = rh.by_sequence(msgs, "/evadrive/response")
    scenes = rh.by_sequence(msgs, "/evadrive/scene")
    assert len(reqs) == len(resps) == len(scenes) == len(sent) + 1  # + the KServe scene
    assert recorded["recorded_metric"] == len(sent) + 1
    schemas = {t: name for t, name, _, _ in msgs}
    assert schemas == {"/evadrive/request": "evadrive.v1.PlanRequest",
                       "/evadrive/response": "evadrive.v1.PlanResponse",
                       "/evadrive/scene": "foxglove.SceneUpdate"}
    # The native requests and answers are the very bytes the caller sent and got (timing too).
    by_id = {r.request_id: (seq, r) for seq, r in reqs.items()}
    for req, resp in sent:
        seq, got_req = by_id[req.request_id]
        assert got_req.SerializeToString() == req.SerializeToString()
        assert resps[seq].SerializeToString() == resp.SerializeToString()
    assert recorded["meta"]["model"] == "tiny" and recorded["meta"]["n_poses"] == "6"


def test_log_time_is_arrival_and_publish_time_the_answer(recorded):
    t0, t1 = recorded["window"]
    for topic, _, m, _ in recorded["msgs"]:
        assert t0 <= m.log_time <= m.publish_time <= t1, topic
        if topic == "/evadrive/request":
            assert m.publish_time == m.log_time
    # Arrival order is the send order (the calls were sequential).
    reqs = sorted((m.log_time, msg.request_id) for t, _, m, msg in recorded["msgs"] if t == "/evadrive/request")
    assert [i for _, i in reqs] == [f"r{i}" for i in range(12)] + ["kserve-1"]


def test_files_rotate_by_size_and_each_is_complete(recorded):
    files = rh.files(recorded["dir"])
    assert len(files) >= 2, files
    for f in files:
        with open(f, "rb") as fh:
            from mcap.reader import make_reader
            summary = make_reader(fh).get_summary()
            assert summary is not None and summary.statistics.schema_count == 4
            # Schemas are FileDescriptorSets holding the message's file and its imports.
            from google.protobuf import descriptor_pb2
            for s in summary.schemas.values():
                fds = descriptor_pb2.FileDescriptorSet.FromString(s.data)
                names = [x.name for x in fds.file]
                if s.name == "foxglove.SceneUpdate":
                    assert names[-1] == "foxglove/SceneUpdate.proto"
                    assert "google/protobuf/timestamp.proto" in names
                else:
                    assert names == ["evadrive/v1/planner.proto"]


def test_kserve_scene_is_recorded_as_its_native_equivalent(recorded):
    reqs = rh.by_sequence(recorded["msgs"], "/evadrive/request")
    resps = rh.by_sequence(recorded["msgs"], "/evadrive/response")
    seq, req = next((s, r) for s, r in reqs.items() if r.request_id == "kserve-1")
    kres, img = recorded["kserve"]
    assert req.scene.image_features.dtype == pb.DTYPE_F32
    assert req.scene.image_features.data == img.astype("<f4").tobytes()
    assert req.iterations == 3 and req.seed == 9
    assert req.preference.WhichOneof("kind") == "weights"
    traj = np.array([[p.x, p.y, p.heading] for p in resps[seq].trajectory.poses], np.float32)
    assert traj.tobytes() == kres.as_numpy("trajectory")[0].tobytes()
    assert resps[seq].final_index == kres.as_numpy("final_index")[0]


def test_foxglove_scene_updates_decode_with_the_published_schemas(recorded):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    raw = [(m, msg) for t, _, m, msg in recorded["msgs"] if t == "/evadrive/scene"]
    resps = rh.by_sequence(recorded["msgs"], "/evadrive/response")
    for m, _ in raw:
        u = SceneUpdate.FromString(m.data)
        ids = [e.id for e in u.entities]
        assert ids == ["candidates", "front", "final", "history", "ego"]
        assert u.deletions[0].type == u.deletions[0].ALL
        ents = {e.id: e for e in u.entities}
        r = resps[m.sequence]
        final = ents["final"].lines[0]
        assert [(p.x, p.y) for p in final.points[1:]] == [(np.float32(p.x), np.float32(p.y)) for p in r.trajectory.poses]
        n_front = len(r.rounds[-1].front)
        final_on_front = r.final_index in [c.index for c in r.rounds[-1].front]
        assert len(ents["front"].lines) == n_front - final_on_front
        assert len(ents["front"].lines) + len(ents["candidates"].lines) + 1 == 16
        colours = {e.id: (e.lines or e.cubes)[0].color for e in u.entities if e.lines or e.cubes}
        # Each kind in its own colour (the candidates entity is empty when all are on the front).
        assert len({(c.r, c.g, c.b) for c in colours.values()}) == len(colours) >= 4
        assert ents["ego"].cubes[0].size.x == 4.5
        assert ents["final"].frame_id == "ego"


def test_render_one_plan_to_png_from_the_recording_alone(recorded):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    ups = [(m, msg) for t, _, m, msg in recorded["msgs"] if t == "/evadrive/scene"]
    m, update = ups[3]
    meta = {kv.key: kv.value for e in update.entities if e.id == "final" for kv in e.metadata}
    out = ARTIFACTS / "recorded-plan.png"
    rh.render(update, out, title=f"recorded plan {meta['request_id']}: K={meta['iterations']}, "
                                 f"final #{meta['final_index']}")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20000


def test_a_full_writer_queue_drops_and_counts_never_blocks(tmp_path):
    s = Server("--record", tmp_path, "--record-queue", "1")
    try:
        g = golden("tiny")
        ego, hist, img = scene_arrays(g, 0)
        n = 200  # under --max-queue, so every scene is admitted

        def reqs():
            for i in range(n):
                yield request(ego, hist, img, k=1, seed=i, request_id=f"b{i}")

        got = list(s.planner.PlanStream(reqs(), timeout=120))
        assert sum(r.WhichOneof("result") == "response" for r in got) == n
        time.sleep(1.5)
        dropped = s.metric("evadrive_record_dropped_total", reason="queue_full")
        written = s.metric("evadrive_recorded_total")
        assert dropped > 0, "a one-record queue under a 200-scene burst dropped nothing"
        assert dropped + written == n
    finally:
        assert s.stop() == 0, s.logs()
    msgs, _ = rh.read(tmp_path)
    assert len(rh.by_sequence(msgs, "/evadrive/request")) == written


def test_files_rotate_within_a_chunk_of_the_size_limit(tmp_path):
    """--record-max-bytes bounds a closed file, summary included: rotation counts the schemas
    (the descriptor sets, about 50 KB here) that the summary section repeats at close, so a file
    overshoots by at most one chunk (a quarter of the limit) and its indexes."""
    limit = 150_000
    s = Server("--record", tmp_path, "--record-max-bytes", str(limit))
    try:
        g = golden("tiny")
        ego, hist, img = scene_arrays(g, 0)
        for i in range(60):
            s.planner.Plan(request(ego, hist, img, k=2, seed=i, request_id=f"r{i}"))
    finally:
        assert s.stop() == 0, s.logs()
    sizes = [f.stat().st_size for f in sorted(tmp_path.glob("*.mcap"))]
    assert len(sizes) >= 3, sizes
    assert all(n <= limit + limit // 4 + 4096 for n in sizes), sizes


def test_total_size_cap_deletes_the_oldest_files(tmp_path):
    """--record-max-total-bytes: the folder never grows past the cap (plus the file being
    written), the oldest files go first, and the deletions are counted."""
    cap, per_file = 120_000, 30_000
    old = tmp_path / "evadrive-0000000000000-1-0000.mcap"      # sorts before anything the server writes
    old.write_bytes(b"\0" * 50_000)
    s = Server("--record", tmp_path, "--record-max-bytes", str(per_file), "--record-max-total-bytes", str(cap))
    try:
        g = golden("tiny")
        ego, hist, img = scene_arrays(g, 0)
        for i in range(60):
            s.planner.Plan(request(ego, hist, img, k=2, seed=i, request_id=f"c{i}"))
        time.sleep(1.5)
        deleted = s.metric("evadrive_record_deleted_files_total")
    finally:
        assert s.stop() == 0, s.logs()
    files = sorted(tmp_path.glob("*.mcap"))
    total = sum(f.stat().st_size for f in files)
    assert not old.exists(), "the oldest file was kept"
    assert deleted >= 2 and total <= cap + 2 * per_file, (deleted, total, [f.stat().st_size for f in files])
    msgs, _ = rh.read(tmp_path)                                 # what is left still reads back
    assert msgs


def test_a_recording_made_before_the_layout_change_replays_bit_for_bit():
    """tests/recording/fixtures/before-layout-d81783a.mcap: 8 native plans on the tiny model
    (K 1..4, presets and custom weights, with and without candidates) recorded by the server
    built from commit d81783a, before issue 16's redesign (typed backend, validation once, one
    shape). The current binary must answer every one bit for bit."""
    fixture = ROOT / "tests" / "recording" / "fixtures"
    s = Server()
    try:
        j = json.loads(rh.client("--addr", s.addr, "replay", fixture, "--json").stdout)
        assert j["ok"] and j["match"] == 8, j
    finally:
        assert s.stop() == 0
