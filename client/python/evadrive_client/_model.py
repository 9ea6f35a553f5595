"""The client's types (numpy results of fixed dtype), the request builder and the conversions from
protobuf, shared by `Planner` and `AsyncPlanner`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import grpc
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._stubs import planner_pb2 as pb

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
# One scene as numpy inputs: ego status [d_ego], history [n_history, 3], image features
# [n_image_tokens, d_image] (float32, or float16 sent as DTYPE_F16).
SceneArrays = Tuple[ArrayLike, ArrayLike, ArrayLike]

# The proto package of the generated stubs: the API version this client speaks.
API_VERSION: str = pb.DESCRIPTOR.package
SERVICE: str = pb.DESCRIPTOR.services_by_name["Planner"].full_name

# Preset names -> the proto's Preset values, read from the enum (PRESET_AGGRESSIVE -> "aggressive"),
# so the names are the API's. Their weights are the served model's: `ModelInfo.presets`.
PRESETS: Dict[str, int] = {v.name[len("PRESET_"):].lower(): v.number
                           for v in pb.Preset.DESCRIPTOR.values if v.number != pb.PRESET_UNSPECIFIED}

_STATUS = {c.value[0]: c for c in grpc.StatusCode}


class PlannerError(Exception):
    """The server refused a call: `code` is the grpc.StatusCode, `details` its message;
    `request_id` names the scene when one scene of a stream failed."""

    def __init__(self, code: grpc.StatusCode, details: str, request_id: str = ""):
        super().__init__(f"{code.name}: {details}" + (f" (request {request_id})" if request_id else ""))
        self.code, self.details, self.request_id = code, details, request_id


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
    objectives: List[str]
    presets: Dict[str, List[float]]   # the served model's presets: name -> NC, DAC, EP, TTC, C weights
    default_iterations: int
    max_iterations: int
    default_guidance: int
    max_batch: int
    loop: str = ""                     # "elitist" or "paper" (models/README.md §6)
    n_elite: int = 0
    model_version: str = ""            # manifest version, else sha256-<16 hex> of the weights
    elite_step: float = 0.0            # the loop's steps (models/README.md §6 step 2)
    offspring_step: float = 1.0
    raw: Optional[pb.ModelInfoResponse] = field(repr=False, default=None)


@dataclass
class Round:
    front: I64                  # [F]: candidate indices on the Pareto front
    front_trajectories: F32     # [F, n_poses, 3]
    front_rewards: F32          # [F, 5]: NC, DAC, EP, TTC, C
    crowding: F64               # [F]
    guidance: I64               # [M] (empty in the last round)
    elites: I64 = field(default_factory=lambda: np.zeros(0, np.int64))  # [E'] (elitist loop)
    candidates: Optional[F32] = None          # [N, n_poses, 3] when asked
    candidate_rewards: Optional[F32] = None   # [N, 5]
    ranks: Optional[I64] = None               # [N]


@dataclass
class Plan:
    trajectory: F32             # [n_poses, 3]: x, y, heading in the ego frame
    final_index: int
    final_rewards: F32          # [5]
    rounds: List[Round]
    iterations: int
    guidance: int
    preference: F32             # [5], normalised
    queue_ms: float
    compute_ms: float
    batch_size: int
    request_id: str = ""
    model_version: str = ""     # the model that planned this answer


def _traj(t: pb.Trajectory) -> F32:
    return np.array([[p.x, p.y, p.heading] for p in t.poses], dtype=np.float32).reshape(-1, 3)


def _round(r: pb.Round) -> Round:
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


def plan_from_response(r: pb.PlanResponse) -> Plan:
    """A PlanResponse (e.g. decoded from a recording) as numpy arrays."""
    return Plan(trajectory=_traj(r.trajectory), final_index=r.final_index,
                final_rewards=np.array(list(r.final_rewards), dtype=np.float32),
                rounds=[_round(x) for x in r.rounds], iterations=r.iterations, guidance=r.guidance,
                preference=np.array(list(r.preference), dtype=np.float32),
                queue_ms=r.timing.queue_ms, compute_ms=r.timing.compute_ms,
                batch_size=r.timing.batch_size, request_id=r.request_id,
                model_version=r.model_version)


def model_info_from_response(m: pb.ModelInfoResponse) -> ModelInfo:
    return ModelInfo(
        name=m.name, backend=m.backend, n_candidates=m.n_candidates, n_poses=m.n_poses,
        n_history=m.n_history, n_image_tokens=m.n_image_tokens, d_image=m.d_image, d_ego=m.d_ego,
        objectives=list(m.objectives), presets={p.name: list(p.weights) for p in m.presets},
        default_iterations=m.default_iterations, max_iterations=m.max_iterations,
        default_guidance=m.default_guidance, max_batch=m.max_batch, loop=m.loop,
        n_elite=m.n_elite, model_version=m.model_version, elite_step=m.elite_step,
        offspring_step=m.offspring_step, raw=m)


def stream_result(r: pb.PlanStreamResponse) -> Union[Plan, PlannerError]:
    """One answer of PlanStream: the plan, or the scene's refusal as a PlannerError (not raised)."""
    if r.WhichOneof("result") == "response":
        return plan_from_response(r.response)
    e = r.error
    return PlannerError(_STATUS.get(e.code, grpc.StatusCode.UNKNOWN), e.message, e.request_id)


def build_request(info: ModelInfo, ego_status: ArrayLike, history: ArrayLike, image_features: ArrayLike, *,
                  preset: Union[str, int, None] = None, weights: Optional[Sequence[float]] = None,
                  iterations: int = 0, guidance: int = 0, seed: int = 0, candidates: bool = False,
                  request_id: str = "") -> pb.PlanRequest:
    """The PlanRequest for numpy inputs, shapes checked against `info`: ego [d_ego], history
    [n_history, 3], image features [n_image_tokens, d_image] as float32 (float16 is sent as
    DTYPE_F16). `preset` is a name of PRESETS (or a pb.Preset value), `weights` five numbers
    NC, DAC, EP, TTC, C; neither: the server's default (balanced)."""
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
        if isinstance(preset, str):
            if preset not in PRESETS:
                raise ValueError(f"unknown preset {preset!r}: {sorted(PRESETS)}")
            preset = PRESETS[preset]
        elif preset not in PRESETS.values():
            raise ValueError(f"unknown preset {preset!r}: {sorted(PRESETS)}")
        pref = pb.Preference(preset=pb.Preset.Name(preset))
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


def in_order(results: List[Union[Plan, PlannerError]], n: int, return_exceptions: bool) -> list:
    """Stream answers (matched by request_id "0".."n-1") in request order."""
    out: list = [None] * n
    for r in results:
        out[int(r.request_id)] = r
    for i, r in enumerate(out):
        if r is None:
            out[i] = r = PlannerError(grpc.StatusCode.UNKNOWN, "the stream ended without this answer", str(i))
        if isinstance(r, PlannerError) and not return_exceptions:
            raise r
    return out
