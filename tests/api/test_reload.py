"""Model reload without downtime (server/src/reload.rs), and the model version in every answer.

The reloads swap the tiny model for a copy with perturbed weights (same sizes, another
content version), under open-loop load, through each trigger: SIGHUP, KServe's
RepositoryModelLoad, and --watch-interval-s.
"""
import json
import shutil
import signal
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2
from safetensors.numpy import load_file, save_file

from evadrive.contract.export import model_version
from harness import ROOT, Server, planner_pb2
from harness.scenes import golden, request, scene_arrays

TINY = ROOT / "models" / "tiny"


def perturbed_copy(dst):
    """models/tiny with every actor and critic weight scaled by 1.01: same sizes, new version."""
    shutil.copytree(TINY, dst, dirs_exist_ok=True)
    for f in ("actor.safetensors", "critic.safetensors"):
        t = load_file(str(TINY / f))
        save_file({k: (v * np.float32(1.01)).astype(np.float32) for k, v in t.items()}, str(dst / f))
    return dst


def swap_in(folder, source):
    """Replaces the folder's files the way a deploy would: each written beside, then renamed."""
    for f in ("manifest.json", "actor.safetensors", "critic.safetensors"):
        tmp = folder / f".{f}.new"
        shutil.copy(source / f, tmp)
        tmp.rename(folder / f)


def reqs():
    g = golden("tiny")
    return [request(*scene_arrays(g, i % 3), k=2, seed=i) for i in range(8)]


def reference_answers(folder):
    """What the model in `folder` answers to reqs(), from a server of its own."""
    s = Server(model=folder)
    try:
        return [s.planner.Plan(r, timeout=30) for r in reqs()]
    finally:
        s.stop()


def strip(resp):
    resp.ClearField("timing")
    return resp.SerializeToString(deterministic=True)


class Load:
    """Open-loop Plan calls (one every `gap` s, none waiting for another) until stopped; records
    each call's send time, finish time, answer or error. Health is polled alongside."""

    def __init__(self, server, gap=0.004):
        self.server, self.gap, self.stop_flag = server, gap, threading.Event()
        self.calls, self.health = [], []
        self.threads = [threading.Thread(target=self._send), threading.Thread(target=self._poll)]
        for t in self.threads:
            t.start()

    def _send(self):
        rs, futures, i = reqs(), [], 0
        while not self.stop_flag.is_set():
            sent = time.monotonic()
            f = self.server.planner.Plan.future(rs[i % len(rs)], timeout=30)
            futures.append((i % len(rs), sent, f))
            i += 1
            time.sleep(self.gap)
        for n, sent, f in futures:
            try:
                self.calls.append((n, sent, f.result()))
            except grpc.RpcError as e:
                self.calls.append((n, sent, e))

    def _poll(self):
        while not self.stop_flag.is_set():
            try:
                self.health.append(self.server.health.Check(health_pb2.HealthCheckRequest(service=""),
                                                            timeout=2).status)
            except grpc.RpcError as e:
                self.health.append(e.code())
            time.sleep(0.02)

    def finish(self):
        self.stop_flag.set()
        for t in self.threads:
            t.join(60)
        return self.calls


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    base = tmp_path_factory.mktemp("reload")
    new = perturbed_copy(base / "new")
    old_answers, new_answers = reference_answers(TINY), reference_answers(new)
    versions = model_version(TINY), model_version(new)
    assert versions[0] != versions[1]
    return base, new, old_answers, new_answers, versions


def check_reload_under_load(server, trigger, models):
    base, new, old_answers, new_answers, (v_old, v_new) = models
    load = Load(server)
    time.sleep(0.5)
    trigger()
    deadline = time.time() + 30
    while server.planner.ModelInfo(planner_pb2.ModelInfoRequest()).model_version != v_new:
        assert time.time() < deadline, server.logs()
        time.sleep(0.02)
    swapped_at = time.monotonic()
    time.sleep(0.5)
    calls = load.finish()
    failed = [c for c in calls if isinstance(c[2], grpc.RpcError)]
    assert not failed, [(c[2].code(), c[2].details()) for c in failed[:5]]
    seen = {"old": 0, "new": 0}
    for n, sent, resp in calls:
        # Every answer is tagged with the model that made it, and is that model's answer.
        want = {v_old: old_answers, v_new: new_answers}[resp.model_version][n]
        assert strip(resp) == strip(want), (n, resp.model_version)
        seen["old" if resp.model_version == v_old else "new"] += 1
        if sent > swapped_at + 0.05:
            assert resp.model_version == v_new, "a request sent after the swap ran on the old model"
    assert seen["old"] > 10 and seen["new"] > 10, seen
    assert set(load.health) == {health_pb2.HealthCheckResponse.SERVING}, set(load.health)
    return seen


def test_model_info_and_answers_carry_the_content_version(server):
    info = server.planner.ModelInfo(planner_pb2.ModelInfoRequest())
    assert info.model_version == model_version(TINY)
    assert info.model_version.startswith("sha256-") and len(info.model_version) == 7 + 16
    resp = server.planner.Plan(reqs()[0])
    assert resp.model_version == info.model_version


def test_an_explicit_manifest_version_is_reported(tmp_path):
    folder = shutil.copytree(TINY, tmp_path / "m")
    m = json.loads((folder / "manifest.json").read_text())
    m["version"] = "tiny-2026.12.16"
    (folder / "manifest.json").write_text(json.dumps(m))
    s = Server(model=folder)
    try:
        assert s.planner.ModelInfo(planner_pb2.ModelInfoRequest()).model_version == "tiny-2026.12.16"
        assert s.metric("evadrive_model_info", version="tiny-2026.12.16") == 1
    finally:
        s.stop()


def test_sighup_reloads_under_load_and_a_corrupt_folder_keeps_the_old_model(models, tmp_path):
    base, new, _, _, (v_old, v_new) = models
    folder = shutil.copytree(TINY, tmp_path / "served")
    s = Server(model=folder)
    try:
        seen = check_reload_under_load(s, lambda: (swap_in(folder, new), s.proc.send_signal(signal.SIGHUP)),
                                       models)
        print(f"\nSIGHUP under load: {seen['old']} answers on the old model, {seen['new']} on the new, none failed")
        assert s.metric("evadrive_model_reloads_total", result="ok") == 1
        assert s.metric("evadrive_model_info", version=v_new) == 1
        assert s.metric("evadrive_model_info", version=v_old) == 0
        # A corrupt folder: the reload fails, is counted and logged, the new model keeps serving.
        (folder / "actor.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{broken}")
        s.proc.send_signal(signal.SIGHUP)
        deadline = time.time() + 30
        while s.metric("evadrive_model_reloads_total", result="failed") < 1:
            assert time.time() < deadline, s.logs()
            time.sleep(0.05)
        assert "reload failed" in s.logs() and "actor.safetensors" in s.logs()
        assert s.planner.ModelInfo(planner_pb2.ModelInfoRequest()).model_version == v_new
        assert s.planner.Plan(reqs()[0]).model_version == v_new
        assert s.health.Check(health_pb2.HealthCheckRequest(service="")).status == \
            health_pb2.HealthCheckResponse.SERVING
    finally:
        assert s.stop() == 0, s.logs()


def test_repository_model_load_reloads_behind_the_token(models, tmp_path):
    import tritonclient.grpc as tc
    from tritonclient.utils import InferenceServerException
    base, new, _, _, (v_old, v_new) = models
    folder = shutil.copytree(TINY, tmp_path / "served")
    s = Server("--auth-token", "s3cret", model=folder)
    try:
        client = tc.InferenceServerClient(s.addr)
        with pytest.raises(InferenceServerException) as e:
            client.load_model("evadrive")
        assert "UNAUTHENTICATED" in str(e.value)
        auth = {"authorization": "Bearer s3cret"}
        assert client.get_model_repository_index(headers=auth).models[0].version == v_old
        swap_in(folder, new)
        client.load_model("evadrive", headers=auth)   # answers once the new model serves
        assert client.get_model_repository_index(headers=auth).models[0].version == v_new
        assert client.get_model_metadata("evadrive", headers=auth).versions == [v_new]
        with pytest.raises(InferenceServerException) as e:
            client.load_model("other", headers=auth)
        assert "NOT_FOUND" in str(e.value) or "not found" in str(e.value).lower()
        with pytest.raises(InferenceServerException) as e:
            client.unload_model("evadrive", headers=auth)
        assert "does not unload" in str(e.value)
        # A failed load answers with the loader's message; the model keeps serving.
        (folder / "critic.safetensors").write_bytes(b"junk")
        with pytest.raises(InferenceServerException) as e:
            client.load_model("evadrive", headers=auth)
        assert "critic.safetensors" in str(e.value) and "previous model keeps serving" in str(e.value)
        assert client.get_model_repository_index(headers=auth).models[0].version == v_new
        client.close()
    finally:
        assert s.stop() == 0, s.logs()


def test_repository_api_and_sighup_can_be_turned_off(tmp_path):
    import tritonclient.grpc as tc
    from tritonclient.utils import InferenceServerException
    s = Server("--repository-api", "false", "--reload-on-sighup", "false", model=TINY)
    try:
        client = tc.InferenceServerClient(s.addr)
        with pytest.raises(InferenceServerException) as e:
            client.load_model("evadrive")
        assert "UNIMPLEMENTED" in str(e.value)
        client.close()
        # SIGHUP is ignored (not its default action, which would end the server).
        s.proc.send_signal(signal.SIGHUP)
        time.sleep(0.5)
        assert s.proc.poll() is None and "SIGHUP ignored" in s.logs()
        assert s.metric("evadrive_model_reloads_total", result="ok") == 0
        assert s.planner.Plan(reqs()[0]).model_version == model_version(TINY)
    finally:
        s.stop()


def test_watch_reloads_when_the_files_change(models, tmp_path):
    base, new, _, _, (v_old, v_new) = models
    folder = shutil.copytree(TINY, tmp_path / "served")
    s = Server("--watch-interval-s", "1", model=folder)
    try:
        seen = check_reload_under_load(s, lambda: swap_in(folder, new), models)
        assert s.metric("evadrive_model_reloads_total", result="ok") == 1
        assert "trigger" in s.logs() and "watch" in s.logs()
        print(f"\nwatch under load: {seen}")
    finally:
        assert s.stop() == 0, s.logs()
