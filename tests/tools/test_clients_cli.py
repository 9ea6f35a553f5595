"""evadrive-client: plan, info, health, replay (match on a fresh recording, mismatch on an edited
answer and against another model), clear errors."""
import json

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from harness import Server, free_port, planner_pb2 as pb
from harness import recording as rh


@pytest.fixture(scope="module")
def rec_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli-rec")
    s = Server("--record", d)
    yield s, d
    s.stop()


def test_info_health_and_plan(rec_server):
    s, _ = rec_server
    h = rh.client("--addr", s.addr, "health")
    assert h.stdout.strip() == "server: SERVING"
    info = json.loads(rh.client("--addr", s.addr, "info", "--json").stdout)
    assert info["name"] == "tiny" and info["n_candidates"] == 16
    out = rh.client("--addr", s.addr, "plan", "--index", "1", "-k", "3", "--preset", "aggressive", "--seed", "5").stdout
    assert "final: candidate #" in out and "round 2: front" in out and "timing: queue" in out
    j = json.loads(rh.client("--addr", s.addr, "plan", "--index", "1", "-k", "3", "--preset", "aggressive",
                             "--seed", "5", "--json").stdout)
    assert j["iterations"] == 3 and len(j["trajectory"]) == 6 and len(j["rounds"]) == 3
    assert f"final: candidate #{j['final_index']}," in out


def test_plan_from_json_file_and_from_a_recording(rec_server, tmp_path):
    s, d = rec_server
    import numpy as np
    from harness.scenes import golden, scene_arrays
    ego, hist, img = scene_arrays(golden("tiny"), 2)
    f = tmp_path / "scene.json"
    f.write_text(json.dumps({"ego_status": ego.tolist(), "history": hist.tolist(), "image_features": img.tolist()}))
    a = json.loads(rh.client("--addr", s.addr, "plan", "--scene-file", f, "-k", "2", "--seed", "3", "--json").stdout)
    b = json.loads(rh.client("--addr", s.addr, "plan", "--index", "2", "-k", "2", "--seed", "3", "--json").stdout)
    assert a["trajectory"] == b["trajectory"]
    import time
    time.sleep(1.5)  # the writer flushes within a second
    c = rh.client("--addr", s.addr, "plan", "--recording", d, "--index", "0", "--json")
    assert json.loads(c.stdout)["trajectory"]


def test_clear_errors():
    r = rh.client("--addr", f"127.0.0.1:{free_port()}", "info", check=False)
    assert r.returncode == 2 and "cannot reach the server" in r.stderr


def test_refusals_are_named(rec_server):
    s, _ = rec_server
    r = rh.client("--addr", s.addr, "plan", "--weights", "0,0,0,0,0", check=False)
    assert r.returncode == 2 and "server refused: InvalidArgument" in r.stderr and "weights" in r.stderr


def _fresh_recording(tmp_path, compression=None):
    d = tmp_path / "fresh"
    s = Server("--record", d, *(["--record-compression", compression] if compression else []))
    try:
        for i in range(6):
            rh.client("--addr", s.addr, "plan", "--index", i % 3, "-k", 1 + i % 4, "--seed", i,
                      *(["--candidates"] if i % 2 else []), *(["--weights", "1,2,3,4,5"] if i == 4 else []))
    finally:
        assert s.stop() == 0
    return d


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_replay_matches_a_fresh_recording_bit_for_bit(tmp_path, compression):
    d = _fresh_recording(tmp_path, compression)
    # The official readers read every message, from chunks compressed as asked.
    msgs, meta = rh.read(d)
    assert len(rh.by_sequence(msgs, "/evadrive/request")) == len(rh.by_sequence(msgs, "/evadrive/response")) == 6
    for f in rh.files(d):
        with open(f, "rb") as fh:
            chunks = make_reader(fh).get_summary().chunk_indexes
        assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    s = Server()
    try:
        r = rh.client("--addr", s.addr, "replay", d)
        assert "6 match, 0 differ, 0 failed" in r.stdout and "MATCH" in r.stdout
        j = json.loads(rh.client("--addr", s.addr, "replay", d, "--json").stdout)
        assert j["ok"] and j["match"] == 6
    finally:
        s.stop()


def _edit_one_answer(src, dst):
    """Copies a recording, changing the final_index of its second answer."""
    with open(src, "rb") as fi, open(dst, "wb") as fo:
        reader = make_reader(fi)
        w = Writer(fo)
        w.start()
        schemas, channels = {}, {}
        summary = reader.get_summary()
        for sid, sch in summary.schemas.items():
            schemas[sid] = w.register_schema(sch.name, sch.encoding, sch.data)
        for cid, ch in summary.channels.items():
            channels[cid] = w.register_channel(ch.topic, ch.message_encoding, schemas[ch.schema_id])
        edited = 0
        for sch, ch, m in reader.iter_messages():
            data = m.data
            if ch.topic == "/evadrive/response" and edited == 0 and m.sequence == 2:
                r = pb.PlanResponse.FromString(data)
                r.final_index = (r.final_index + 1) % 16
                data = r.SerializeToString()
                edited += 1
            w.add_message(channels[ch.id], m.log_time, data, m.publish_time, m.sequence)
        w.finish()
    assert edited == 1


def test_replay_reports_an_edited_answer_and_another_model(tmp_path):
    d = _fresh_recording(tmp_path)
    src = rh.files(d)[0]
    bad = tmp_path / "edited.mcap"
    _edit_one_answer(src, bad)
    s = Server()
    try:
        r = rh.client("--addr", s.addr, "replay", bad, check=False)
        assert r.returncode == 1
        assert "5 match, 1 differ" in r.stdout and "DIFFER #2" in r.stdout and "final_index" in r.stdout
    finally:
        s.stop()
    # The same recording against the paper model: another model version, reported as such
    # before any answer is compared; compared anyway, the scenes do not fit, and it says so.
    p = Server(model=Server.paper_model())
    try:
        r = rh.client("--addr", p.addr, "replay", d, check=False)
        assert r.returncode == 1 and "0 match" in r.stdout and "6 of another model version" in r.stdout
        assert "version mismatch" in r.stderr and "recording was made with model \"tiny\"" in r.stderr
        r = rh.client("--addr", p.addr, "replay", d, "--across-versions", check=False)
        assert r.returncode == 1 and "0 match" in r.stdout and "6 failed" in r.stdout
    finally:
        p.stop()


def test_replay_against_other_weights_reports_the_version(tmp_path):
    import numpy as np
    import shutil
    from safetensors.numpy import load_file, save_file
    from evadrive.contract.export import model_version
    d = _fresh_recording(tmp_path)
    tiny = Server.paper_model().parent / "tiny"
    other = shutil.copytree(tiny, tmp_path / "tiny-retrained")
    for f in ("actor.safetensors", "critic.safetensors"):
        t = load_file(str(tiny / f))
        save_file({k: (v * np.float32(1.01)).astype(np.float32) for k, v in t.items()}, str(other / f))
    s = Server(model=other)
    try:
        j = json.loads(rh.client("--addr", s.addr, "replay", d, "--json", check=False).stdout)
        assert j["server_model_version"] == model_version(other)
        assert j["recorded_model_versions"] == [model_version(tiny)]
        assert not j["ok"] and j["version_mismatch"] == 6 and j["match"] == 0 and j["differ"] == 0
        assert {i["verdict"] for i in j["items"]} == {"version_mismatch"}
        # Compared anyway, the same scenes give other answers: the version said why first.
        r = rh.client("--addr", s.addr, "replay", d, "--across-versions", check=False)
        assert r.returncode == 1 and "6 differ" in r.stdout and "comparing them anyway" in r.stderr
    finally:
        s.stop()
