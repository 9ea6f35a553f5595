"""The model manifest (README §8) and the configurations of README §13."""
from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "evadrive-model"
FORMAT_VERSION = 2
# Format 3 adds the elitist loop's steps (README §6 step 2); a manifest whose steps are the
# format-2 loop's (elite_step 0, offspring_step 1) is still written as format 2, so an older
# reader refuses only a model whose answers it would get wrong.
STEPPED_FORMAT_VERSION = 3
# Format 4 adds the gather critic (README §5b, issue 34): the manifest's `critic` declares the
# raster the image features carry and the points read around each pose. A pooled-critic model
# is still written as format 2 or 3. A format-4 manifest always holds the steps.
GATHER_FORMAT_VERSION = 4
FORMAT_VERSIONS = (FORMAT_VERSION, STEPPED_FORMAT_VERSION, GATHER_FORMAT_VERSION)
STEP_FIELDS = ("elite_step", "offspring_step")
CRITIC_KINDS = ("gather",)
LOOPS = ("elitist", "paper")
OBJECTIVES = ("NC", "DAC", "EP", "TTC", "C")

# NC:DAC:EP:TTC:C weights (README §13 / the brief)
PRESETS = {
    "conservative": [0.4, 0.2, 0.1, 0.2, 0.1],
    "balanced": [0.2, 0.2, 0.2, 0.2, 0.2],
    "aggressive": [0.1, 0.2, 0.4, 0.1, 0.2],
    "comfort": [0.2, 0.2, 0.1, 0.1, 0.4],
}


def diffusion_coefficients(train_steps: int, beta_start: float, beta_end: float, step: int):
    """(c_a, c_s) = (sqrt(abar_t), sqrt(1 - abar_t)) of the scaled-linear schedule, float64."""
    betas = np.linspace(math.sqrt(beta_start), math.sqrt(beta_end), train_steps, dtype=np.float64) ** 2
    abar = np.cumprod(1.0 - betas)
    return float(np.sqrt(abar[step])), float(np.sqrt(1.0 - abar[step]))


def _diffusion(step: int = 8) -> dict:
    c_a, c_s = diffusion_coefficients(1000, 1e-4, 0.02, step)
    return {"schedule": "scaled_linear", "train_steps": 1000, "beta_start": 1e-4,
            "beta_end": 0.02, "step": step, "c_a": c_a, "c_s": c_s}


@dataclass(frozen=True)
class Config:
    """Every size of a model; field order is the manifest's key order."""
    name: str
    d_model: int
    n_heads: int
    d_ffn: int
    n_candidates: int
    n_poses: int
    n_history: int
    n_image_tokens: int
    d_image: int
    d_ego: int
    n_stage1_layers: int
    n_decoder_layers: int
    d_critic: int
    objectives: list = field(default_factory=lambda: list(OBJECTIVES))
    pose_offset: list = field(default_factory=lambda: [1.2, 20.0, 2.0])
    pose_scale: list = field(default_factory=lambda: [56.9, 46.0, 3.9])
    layer_norm_eps: float = 1e-5
    diffusion: dict = field(default_factory=_diffusion)
    tau: float = 0.5
    # README §6: "elitist" carries the best n_elite front members into the next round and adds a
    # preference term (temperature tau_preference) to the guidance logits; "paper" is Alg. 1 as written.
    loop: str = "elitist"
    n_elite: int = 3
    tau_preference: float = 0.05
    # README §6 step 2: round t >= 1 moves each slot this fraction of the way from its parent (an
    # elite, then the guidance draws) to the network's refinement of it, rewards included.
    elite_step: float = 0.0
    offspring_step: float = 1.0
    default_iterations: int = 2
    max_iterations: int = 4
    default_guidance: int = 4
    presets: dict = field(default_factory=lambda: {k: list(v) for k, v in PRESETS.items()})
    # README §5b (format 4): None is the paper's pooled critic; a dict declares the gather critic
    # {"kind": "gather", "raster": {channels, rows, cols, patch, feature_offset, origin, cell},
    #  "points": [[u, v], ...]}.
    critic: dict = None

    @property
    def gather(self) -> bool:
        return self.critic is not None

    @property
    def raster(self) -> dict:
        return self.critic["raster"]

    @property
    def d_head(self) -> int:
        return self.d_model // self.n_heads

    def preference_bar(self, w):
        """README §6: wbar = w / sum(w), in float64, rounded once to float32 ([..., 5])."""
        w = np.asarray(w, dtype=np.float64)
        total = w[..., 0]
        for k in range(1, w.shape[-1]):
            total = total + w[..., k]
        return (w / total[..., None]).astype(np.float32)

    @property
    def stepped(self) -> bool:
        """Whether the steps differ from the format-2 loop's (the manifest is format 3)."""
        return (self.elite_step, self.offspring_step) != (0.0, 1.0)

    @property
    def format_version(self) -> int:
        if self.gather:
            return GATHER_FORMAT_VERSION
        return STEPPED_FORMAT_VERSION if self.stepped else FORMAT_VERSION

    def to_manifest(self) -> dict:
        version = self.format_version
        m = {"format": FORMAT, "format_version": version}
        for f in dataclasses.fields(self):
            if f.name in STEP_FIELDS and version == FORMAT_VERSION:
                continue
            if f.name == "critic" and version != GATHER_FORMAT_VERSION:
                continue
            m[f.name] = getattr(self, f.name)
        return m

    def to_json(self) -> str:
        # Python floats print shortest-round-trip, so c_a/c_s are the exact float64 values.
        return json.dumps(self.to_manifest(), indent=2) + "\n"

    @staticmethod
    def from_manifest(m: dict, source: str = "manifest.json") -> "Config":
        if m.get("format") != FORMAT:
            raise ValueError(f"{source}: unknown format {m.get('format')!r} (expected {FORMAT!r})")
        version = m.get("format_version")
        if version not in FORMAT_VERSIONS:
            raise ValueError(f"{source}: format_version {version!r}, this loader reads "
                             f"{', '.join(map(str, FORMAT_VERSIONS[:-1]))} and {FORMAT_VERSIONS[-1]}")
        names = [f.name for f in dataclasses.fields(Config)]
        if version == FORMAT_VERSION:          # format 2 has no steps: its loop is (0, 1)
            names = [n for n in names if n not in STEP_FIELDS]
        if version != GATHER_FORMAT_VERSION:   # formats 2 and 3: the pooled critic
            names = [n for n in names if n != "critic"]
        missing = [n for n in names if n not in m]
        if missing:
            raise ValueError(f"{source}: missing field(s) {missing}")
        extra = sorted(set(m) - set(names) - {"format", "format_version", "version"})
        if extra:
            raise ValueError(f"{source}: unknown field(s) {extra}")
        v = m.get("version", "")
        if not (isinstance(v, str) and len(v) <= 128 and all(33 <= ord(c) < 127 for c in v)):
            raise ValueError(f"{source}: version must be at most 128 printable ASCII characters without spaces")
        cfg = Config(**{n: m[n] for n in names})
        if cfg.d_model % cfg.n_heads or cfg.d_model % 2:
            raise ValueError(f"{source}: d_model must be even and divisible by n_heads")
        if list(cfg.objectives) != list(OBJECTIVES):
            raise ValueError(f"{source}: objectives must be {list(OBJECTIVES)}")
        if cfg.loop not in LOOPS:
            raise ValueError(f"{source}: loop must be one of {list(LOOPS)}, found {cfg.loop!r}")
        if cfg.loop == "paper" and cfg.n_elite != 0:
            raise ValueError(f"{source}: the paper loop needs n_elite = 0")
        if cfg.loop == "elitist" and not 1 <= cfg.n_elite < cfg.n_candidates:
            raise ValueError(f"{source}: the elitist loop needs 1 <= n_elite < n_candidates")
        if not cfg.tau_preference > 0:
            raise ValueError(f"{source}: tau_preference must be positive")
        steps = (cfg.elite_step, cfg.offspring_step)
        if not all(isinstance(a, (int, float)) and 0.0 <= a <= 1.0 for a in steps):
            raise ValueError(f"{source}: elite_step and offspring_step must be in [0, 1]")
        if version == STEPPED_FORMAT_VERSION and not cfg.stepped:
            raise ValueError(f"{source}: format_version 3 with the format-2 steps (0, 1); write 2")
        if cfg.loop == "paper" and cfg.stepped:
            raise ValueError(f"{source}: the paper loop has no steps (elite_step 0, offspring_step 1)")
        if version == GATHER_FORMAT_VERSION:
            check_gather(cfg, source)
        return dataclasses.replace(cfg, elite_step=float(cfg.elite_step),
                                   offspring_step=float(cfg.offspring_step))

    @staticmethod
    def read(path) -> "Config":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: missing")
        return Config.from_manifest(json.loads(path.read_text()), str(path))

    def write(self, path) -> None:
        Path(path).write_text(self.to_json())


def check_gather(cfg: Config, source: str) -> None:
    """README §5b's rules for a format-4 `critic`; raises ValueError naming the file."""
    c = cfg.critic
    if not isinstance(c, dict) or c.get("kind") not in CRITIC_KINDS:
        raise ValueError(f"{source}: critic.kind must be one of {list(CRITIC_KINDS)}")
    if set(c) != {"kind", "raster", "points"}:
        raise ValueError(f"{source}: critic must have exactly kind, raster and points")
    r = c["raster"]
    keys = {"channels", "rows", "cols", "patch", "feature_offset", "origin", "cell"}
    if not isinstance(r, dict) or set(r) != keys:
        raise ValueError(f"{source}: critic.raster must have exactly {sorted(keys)}")
    ints = [r["channels"], r["rows"], r["cols"], r["feature_offset"], *r["patch"]]
    if len(r["patch"]) != 2 or not all(isinstance(v, int) and v >= 0 for v in ints) or min(ints[:3]) < 1 \
            or min(r["patch"]) < 1:
        raise ValueError(f"{source}: critic.raster channels, rows, cols, patch must be positive integers")
    ph, pw = r["patch"]
    if r["rows"] % ph or r["cols"] % pw or (r["rows"] // ph) * (r["cols"] // pw) != cfg.n_image_tokens:
        raise ValueError(f"{source}: critic.raster: (rows / patch[0]) x (cols / patch[1]) patches must tile "
                         f"the {cfg.n_image_tokens} image tokens")
    if r["feature_offset"] + r["channels"] * ph * pw > cfg.d_image:
        raise ValueError(f"{source}: critic.raster: feature_offset + channels x patch cells exceeds d_image "
                         f"{cfg.d_image}")
    finite = lambda v: isinstance(v, (int, float)) and math.isfinite(v)  # noqa: E731
    if len(r["origin"]) != 2 or not all(map(finite, r["origin"])) or not (finite(r["cell"]) and r["cell"] > 0):
        raise ValueError(f"{source}: critic.raster: origin must be two finite numbers and cell positive")
    pts = c["points"]
    if not (isinstance(pts, list) and 1 <= len(pts) <= 64 and all(len(p) == 2 and all(map(finite, p)) for p in pts)):
        raise ValueError(f"{source}: critic.points must be 1 to 64 pairs of finite numbers")


def paper_loop(manifest: dict) -> dict:
    """The same model under the paper's literal loop (README §6): no elites, no steps (format 2)."""
    if "critic" in manifest:               # format 4 keeps its critic, with format 2's steps
        return dict(manifest, loop="paper", n_elite=0, elite_step=0.0, offspring_step=1.0)
    m = {k: v for k, v in manifest.items() if k not in STEP_FIELDS}
    return dict(m, format_version=FORMAT_VERSION, loop="paper", n_elite=0)


TINY = Config(name="tiny", d_model=32, n_heads=4, d_ffn=48, n_candidates=16, n_poses=6,
              n_history=3, n_image_tokens=10, d_image=20, d_ego=8, n_stage1_layers=2,
              n_decoder_layers=1, d_critic=24, default_guidance=4)
PAPER = Config(name="paper", d_model=256, n_heads=8, d_ffn=1024, n_candidates=64, n_poses=8,
               n_history=4, n_image_tokens=256, d_image=512, d_ego=8, n_stage1_layers=2,
               n_decoder_layers=2, d_critic=256, default_guidance=8, loop="paper", n_elite=0)
# Trained on the synthetic world (evadrive.train); sized for 2 CPU cores (README §13, §16).
DEMO_COARSE = Config(name="demo", d_model=64, n_heads=4, d_ffn=128, n_candidates=20, n_poses=8,
                     n_history=4, n_image_tokens=32, d_image=32, d_ego=8, n_stage1_layers=2,
                     n_decoder_layers=1, d_critic=64, default_guidance=4, n_elite=4,
                     elite_step=0.15, offspring_step=0.15)
# The served demo (issue 34): the coarse demo's actor and the gather critic (README §5b) over
# features.encode(fine=True): each of the 32 tokens appends its 8 m x 8 m patch of a 1 m raster
# of 12 channels (drivable, route, the others' occupancy at the 8 pose times, static, lane
# centres) to its 32 coarse features; 13 points: the ego box and four reads ahead for TTC.
DEMO_CRITIC = {
    "kind": "gather",
    "raster": {"channels": 12, "rows": 64, "cols": 32, "patch": [8, 8], "feature_offset": 32,
               "origin": [-8.0, -16.0], "cell": 1.0},
    "points": [[u, v] for u in (-2.45, 0.0, 2.45) for v in (-1.0, 0.0, 1.0)]
              + [[u, 0.0] for u in (5.0, 8.0, 12.0, 16.0)],
}
# Format 2's steps (0, 1): with a critic that rates each candidate's own poses, a short step's
# interpolated rewards only blur what it rated (models/eval/README.md, chosen on validation).
DEMO = dataclasses.replace(DEMO_COARSE, d_image=32 + 12 * 64, critic=DEMO_CRITIC, elite_step=0.0,
                           offspring_step=1.0)
# The demo model fine-tuned on highway-env scenes (evadrive.train.highway_chain, issue 18); same
# shapes, format 2's loop (its closed-loop evaluation ran on it).
HIGHWAY = dataclasses.replace(DEMO_COARSE, name="highway", elite_step=0.0, offspring_step=1.0)
# Tried, not shipped (issue 34; models/eval/README.md): the highway model's actor with the demo's
# gather critic trained on highway-env episodes' fine inputs (train_critic --config highway-gather).
HIGHWAY_GATHER = dataclasses.replace(HIGHWAY, d_image=32 + 12 * 64, critic=DEMO_CRITIC)
# tiny's sizes with format 3's steps (README §6 step 2), distinct so a swap of the two shows.
STEPPED = dataclasses.replace(TINY, name="stepped", elite_step=0.25, offspring_step=0.5)
# tiny's sizes with the gather critic (format 4, README §5b) and the steps: the last 12 of the
# 20 image features of each of the 10 tokens hold a 2 x 2 patch of a 3-channel 10 x 4 raster
# of 4 m cells (x 0..40 m, y -12..4 m); the points cover the box, one read behind and ahead.
GATHERED = dataclasses.replace(STEPPED, name="gathered", critic={
    "kind": "gather",
    "raster": {"channels": 3, "rows": 10, "cols": 4, "patch": [2, 2], "feature_offset": 8,
               "origin": [0.0, -12.0], "cell": 4.0},
    "points": [[0.0, 0.0], [2.45, 1.0], [-2.45, -1.0], [8.0, 0.0]]})
CONFIGS = {"tiny": TINY, "paper": PAPER, "demo": DEMO, "demo-coarse": DEMO_COARSE, "highway": HIGHWAY, "stepped": STEPPED,
           "gathered": GATHERED}
RANDOM_CONFIGS = ("tiny", "paper", "stepped", "gathered")   # seeded random weights (make_models) and golden vectors
