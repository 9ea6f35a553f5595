"""A small typed client of the EvaDrive planning service: numpy arrays in, numpy arrays out.

    from evadrive_client import Planner
    with Planner("127.0.0.1:50051") as p:
        plan = p.plan(ego_status, history, image_features, preset="aggressive", iterations=2, seed=1)
        plan.trajectory          # float32 [n_poses, 3]: x, y, heading in the ego frame
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import grpc
import numpy as np

from ._stubs import planner_pb2 as pb
from ._stubs import planner_pb2_grpc as rpc

__all__ = ["Planner", "Plan", "Round", "ModelInfo", "PlannerError", "pb"]

PRESETS = {"conservative": pb.PRESET_CONSERVATIVE, "balanced": pb.PRESET_BALANCED,
           "aggressive": pb.PRESET_AGGRESSIVE, "comfort": pb.PRESET_COMFORT}


class PlannerError(Exception):
    """The server refused a call: `code` is the grpc.StatusCode, `details` its message."""

    def __init__(self, code: grpc.StatusCode, details: str):
        super().__init__(f"{code.name}: {details}")
        self.code, self.details = code, details


@dataclass
class ModelInfo:
    name: str
    backend: str
    n_candidates: int
    n_poses: int
    n_history: int
    n_image_tokens: int
    d_image: int
    d_ego: int
    objectives: list
    presets: dict
    default_iterations: int
    max_iterations: int
    default_guidance: int
    max_batch: int
    loop: str = ""                 # "elitist" or "paper" (models/README.md §6)
    n_elite: int = 0
    raw: object = field(repr=False, default=None)


@dataclass
class Round:
    front: np.ndarray               # int [F]: candidate indices on the Pareto front
    front_trajectories: np.ndarray  # float32 [F, n_poses, 3]
    front_rewards: np.ndarray       # float32 [F, 5]: NC, DAC, EP, TTC, C
    crowding: np.ndarray            # float64 [F]
    guidance: np.ndarray            # int [M] (empty in the last round)
    elites: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # int [E'] (elitist loop)
    candidates: Optional[np.ndarray] = None         # float32 [N, n_poses, 3] when asked
    candidate_rewards: Optional[np.ndarray] = None  # float32 [N, 5]
    ranks: Optional[np.ndarray] = None              # int [N]


@dataclass
class Plan:
    trajectory: np.ndarray     # float32 [n_poses, 3]
    final_index: int
    final_rewards: np.ndarray  # float32 [5]
    rounds: list
    iterations: int
    guidance: int
    preference: np.ndarray     # float32 [5], normalised
    queue_ms: float
    compute_ms: float
    batch_size: int
    request_id: str = ""


def _traj(t) -> np.ndarray:
    return np.array([[p.x, p.y, p.heading] for p in t.poses], dtype=np.float32).reshape(-1, 3)


def _round(r) -> Round:
    out = Round(
        front=np.array([c.index for c in r.front], dtype=np.int64),
        front_trajectories=np.stack([_traj(c.trajectory) for c in r.front]) if r.front else np.zeros((0, 0, 3), np.float32),
        front_rewards=np.array([list(c.rewards) for c in r.front], dtype=np.float32).reshape(-1, 5),
        crowding=np.array([c.crowding_distance for c in r.front], dtype=np.float64),
        guidance=np.array(list(r.guidance), dtype=np.int64),
        elites=np.array(list(r.elites), dtype=np.int64),
    )
    if r.candidates:
        out.candidates = np.stack([_traj(c.trajectory) for c in r.candidates])
        out.candidate_rewards = np.array([list(c.rewards) for c in r.candidates], dtype=np.float32)
        out.ranks = np.array([c.rank for c in r.candidates], dtype=np.int64)
    return out


def plan_from_response(r) -> Plan:
    """A PlanResponse (e.g. decoded from a recording) as numpy arrays."""
    return Plan(trajectory=_traj(r.trajectory), final_index=r.final_index,
                final_rewards=np.array(list(r.final_rewards), dtype=np.float32),
                rounds=[_round(x) for x in r.rounds], iterations=r.iterations, guidance=r.guidance,
                preference=np.array(list(r.preference), dtype=np.float32),
                queue_ms=r.timing.queue_ms, compute_ms=r.timing.compute_ms,
                batch_size=r.timing.batch_size, request_id=r.request_id)


class Planner:
    """A connection to the service. Shapes are checked against ModelInfo before sending."""

    def __init__(self, addr: str = "127.0.0.1:50051", token: Optional[str] = None, timeout: float = 30.0):
        self.addr, self.timeout = addr, timeout
        self._meta = [("authorization", f"Bearer {token}")] if token else None
        self.channel = grpc.insecure_channel(addr, options=[
            ("grpc.max_send_message_length", 256 << 20), ("grpc.max_receive_message_length", 256 << 20)])
        self.stub = rpc.PlannerStub(self.channel)
        self._info: Optional[ModelInfo] = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        self.channel.close()

    def _call(self, method, req):
        try:
            return method(req, timeout=self.timeout, metadata=self._meta)
        except grpc.RpcError as e:
            raise PlannerError(e.code(), e.details()) from None

    def info(self) -> ModelInfo:
        if self._info is None:
            m = self._call(self.stub.ModelInfo, pb.ModelInfoRequest())
            self._info = ModelInfo(
                name=m.name, backend=m.backend, n_candidates=m.n_candidates, n_poses=m.n_poses,
                n_history=m.n_history, n_image_tokens=m.n_image_tokens, d_image=m.d_image, d_ego=m.d_ego,
                objectives=list(m.objectives), presets={p.name: list(p.weights) for p in m.presets},
                default_iterations=m.default_iterations, max_iterations=m.max_iterations,
                default_guidance=m.default_guidance, max_batch=m.max_batch, loop=getattr(m, "loop"),
                n_elite=m.n_elite, raw=m)
        return self._info

    def request(self, ego_status, history, image_features, *, preset: Optional[str] = None,
                weights: Optional[Sequence[float]] = None, iterations: int = 0, guidance: int = 0,
                seed: int = 0, candidates: bool = False, request_id: str = "") -> "pb.PlanRequest":
        """The PlanRequest for numpy inputs: ego [d_ego], history [n_history, 3], image features
        [n_image_tokens, d_image] as float32 (float16 is sent as DTYPE_F16)."""
        info = self.info()
        ego = np.asarray(ego_status, dtype=np.float32).reshape(-1)
        hist = np.asarray(history, dtype=np.float32)
        img = np.asarray(image_features)
        if ego.shape != (info.d_ego,):
            raise ValueError(f"ego_status has shape {ego.shape}, the model needs ({info.d_ego},)")
        if hist.shape != (info.n_history, 3):
            raise ValueError(f"history has shape {hist.shape}, the model needs ({info.n_history}, 3)")
        if img.shape != (info.n_image_tokens, info.d_image):
            raise ValueError(f"image_features has shape {img.shape}, the model needs "
                             f"({info.n_image_tokens}, {info.d_image})")
        if img.dtype == np.float16:
            dtype, data = pb.DTYPE_F16, img.astype("<f2").tobytes()
        else:
            dtype, data = pb.DTYPE_F32, img.astype("<f4").tobytes()
        if preset is not None and weights is not None:
            raise ValueError("give a preset or weights, not both")
        pref = None
        if preset is not None:
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r}: {sorted(PRESETS)}")
            pref = pb.Preference(preset=PRESETS[preset])
        elif weights is not None:
            w = [float(x) for x in weights]
            if len(w) != 5:
                raise ValueError("weights are five numbers NC, DAC, EP, TTC, C")
            pref = pb.Preference(weights=pb.Weights(nc=w[0], dac=w[1], ep=w[2], ttc=w[3], c=w[4]))
        return pb.PlanRequest(
            request_id=request_id,
            scene=pb.Scene(ego_status=ego.tolist(), history=hist.reshape(-1).tolist(),
                           image_features=pb.ImageFeatures(tokens=img.shape[0], channels=img.shape[1],
                                                           dtype=dtype, data=data)),
            preference=pref, iterations=iterations, guidance=guidance, seed=seed,
            return_candidates=candidates)

    def plan(self, ego_status, history, image_features, **kw) -> Plan:
        """Plans one scene; keyword arguments as for `request`. Raises PlannerError on refusal."""
        req = self.request(ego_status, history, image_features, **kw)
        return plan_from_response(self._call(self.stub.Plan, req))
