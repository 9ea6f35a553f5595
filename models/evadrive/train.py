"""APO training of the actor and critic on the synthetic world (paper appendix; README §16, §17).

    python -m evadrive.train --config demo --out models/demo

Data: `--train` / `--val` scenes of world.py with their expert proposals (scores, progress and
time margin) and features, generated once and cached under models/.cache (ignored by git).
Anchors: k-means of the training experts (as DiffusionDrive's vocabulary). Every step runs the
manifest's multi-round loop of README §6 in the graph for K rounds, K drawn uniformly from
1..max_iterations per batch (`--rounds` caps it), with the round embedding t and the elites
spliced as the server does, so training matches serving for every K. Preferences: per scene a
preset (half) or a Dirichlet(1) draw over the simplex (half); the actor and critic see wbar.

Generator (actor) and critic alternate in cycles of `--cycle` epochs (paper: 5), actor first:
- actor: L_imitation towards the *preference-conditioned expert* (expert.preferred: the
  proposal maximising PDMS + caution(w) x time margin; README §16): L1 of the candidate nearest
  to it, on T_pred and on the stage-I poses Y1, plus classification of that candidate by the
  critic's preference-weighted logits; in rounds t >= 1 also the mean L1 of each refined
  (non-elite) slot to its anchor moved `--refine-step` of the way to the expert (1: the expert
  itself), so that every round is a step of improvement from the front members it starts at)
  + L_diversity (mean pairwise similarity exp(-dist / 2 m) of a scene's candidates, the
  mutual-information proxy) + L_adv = -E[wbar . r] over the refined slots + lambda KL(pi || pi_ref),
  with pi a Gaussian of fixed 1 m scale around T_pred and pi_ref the actor frozen at the start of
  the cycle. The first actor cycle is imitation only (the critic has not been trained yet).
- critic: BCE of r against the scorer's sub-scores of the candidates of every round, + a listwise
  ranking loss (ListNet: cross-entropy between softmax(wbar . s / T) of the true sub-scores s and
  softmax(wbar . r / T) over each scene's candidates of all rounds, T = LIST_T), so the critic
  learns to order the candidates the final pick chooses among, + the adversarial alignment
  E_gen[wbar . r] - E_expert[wbar . r] (expert-anchored candidates up, generated ones down).
Outputs: the model folder (export.save) of the epoch with the best validation PDMS (the README §6
planner, K = 2, balanced, on the validation split), `models/train/<config>_log.csv` (one row per
epoch) and `models/train/<config>_curve.png`.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import csv
import math
import os
import pickle
import time
from pathlib import Path

import numpy as np

from .expert import constant_velocity
from . import expert, features, labelled, pareto, scorer
from .config import CONFIGS, PRESETS
from .world import DT

ROOT = Path(__file__).resolve().parent.parent
SUB = scorer.SUBSCORES
W = {"traj": 1.0, "heading": 5.0, "y1": 0.5, "cls": 0.1, "div": 0.05, "adv": 0.1, "kl": 0.05,
     "adv_critic": 0.05, "rank": 0.1}
LIST_T = 0.05          # ListNet temperature on wbar . r (rewards in [0, 1])


# --- data ---------------------------------------------------------------------------------

def _make(args):
    split, i = args
    return _arrays(labelled.generate(split, i))


def _make_episode(args):
    """The scenes of one highway-env episode with their arrays."""
    from . import highway_data
    return [_arrays(sc) for sc in highway_data.episode(*args)]


def _arrays(sc):
    """A labelled scene's features, expert proposals and their scores (PDMS, progress, margin)."""
    # a highway-env scene holds the inputs inference would see (highway_data.py)
    f = dict(sc.inputs) if getattr(sc, "inputs", None) is not None else features.encode(sc)
    props = expert.proposals(sc)
    sp = scorer.score(sc, props)
    f["proposals"] = props.astype(np.float32)
    f["prop_score"] = np.stack([sp["PDMS"], sp["progress"], scorer.margin(sc, props)], -1)
    return sc, f


def cache_path(split: str, n: int, cache: Path, data: str = "world", model: Path = None) -> Path:
    """Where `dataset` keeps its pickle. DAgger's scenes: one cache per model and tracking
    controller that drove them, the model named by its weights (`export.content_version`), not by
    its folder, whose name in the chain carries the pid: a rerun finds them, another model does not."""
    driver = ""
    if model is not None:
        from .closed_loop import Tracker
        from .export import content_version
        driver = f"{content_version(model)}_{Tracker.VERSION.replace(' ', '')}_"
    # highway-env inputs hold the others' roll-out (highway.prediction()): one cache per kind;
    # v4: scenes made since the IDM parameters are reset per episode (highway._idm_shipped)
    from .highway import prediction
    return cache / (f"{split}_{n}_v2.pkl" if data == "world" else f"highway_{split}_{driver}{n}_{prediction()}_v4.pkl")


def dataset(split: str, n: int, workers: int, cache: Path, data: str = "world", model: Path = None):
    """(scenes, arrays) for the first n scenes of split, cached as a pickle: world.py's scenes
    0..n-1, or (data "highway") the scenes of highway-env episodes 0, 1, ... (highway_data.py),
    driven by highway-env's IDM/MOBIL or (split "dagger") by `model`."""
    path = cache_path(split, n, cache, data, model)
    if path.is_file():
        return pickle.loads(path.read_bytes())
    from multiprocessing import Pool

    from tqdm import tqdm
    with Pool(workers) as pool:
        if data == "world":
            out = list(tqdm(pool.imap(_make, [(split, i) for i in range(n)], chunksize=16),
                            total=n, desc=f"scenes {split}"))
        else:                            # episodes in order until n scenes (deterministic)
            out, j, bar = [], 0, tqdm(total=n, desc=f"highway-env scenes {split}")
            while len(out) < n:
                jobs = [(split, j + i) + ((str(model),) if model is not None else ()) for i in range(4 * workers)]
                for got in pool.map(_make_episode, jobs):
                    out.extend(got), bar.update(len(got))
                j += 4 * workers
            out = out[:n]
    scenes = [s for s, _ in out]
    arrays = {k: np.stack([f[k] for _, f in out])
              for k in ("ego_status", "history", "image_features", "proposals", "prop_score")}
    arrays["expert"] = np.stack([s.expert for s in scenes]).astype(np.float32)
    data = (scenes, arrays)
    cache.mkdir(parents=True, exist_ok=True)
    part = path.with_name(path.name + f".{os.getpid()}.part")   # a killed run leaves no half cache
    part.write_bytes(pickle.dumps(data))
    part.replace(path)
    return data


def kmeans_anchors(expert: np.ndarray, k: int, seed: int, iters: int = 50) -> np.ndarray:
    """k-means over expert trajectories [S, P, 3] (x, y and 5 x heading) -> [k, P, 3]."""
    g = np.random.default_rng(seed)
    X = (expert * np.array([1, 1, 5.0])).reshape(len(expert), -1)
    C = X[g.choice(len(X), k, replace=False)]
    for _ in range(iters):
        lab = ((X[:, None] - C[None]) ** 2).sum(-1).argmin(1)
        for j in range(k):
            if (lab == j).any():
                C[j] = X[lab == j].mean(0)
            else:                                   # an empty cluster takes the worst-fit point
                C[j] = X[((X - C[lab]) ** 2).sum(-1).argmax()]
    return (C.reshape(k, -1, 3) / np.array([1, 1, 5.0])).astype(np.float32)


# --- the multi-round loop in the graph ----------------------------------------------------

def rollout(actor, critic, cache, vocab, rounds: int, M: int, gen, seeds, w):
    """Rounds of README §6 (the manifest's loop, elitist or paper) with torch noise.

    Returns [(Y1, T_pred, A_hat, r, anchors, eps, new)] per round; `new` [B, N] marks the slots
    the network refined this round (False for the elites carried in from the previous round).
    """
    import torch
    cfg = actor.cfg
    B = cache.ego.shape[0]
    N, P = cfg.n_candidates, cfg.n_poses
    elitist = cfg.loop == "elitist"
    wb, wn = cache.wbar.detach().double().numpy(), w.double().numpy()
    anchors = vocab.expand(B, N, P, 3)
    out, carry = [], None
    ar = torch.arange(B)[:, None]
    for t in range(rounds):
        eps = torch.randn(B, N, P, 3, generator=gen)
        y1, traj, a_hat = actor.propose(cache, anchors, eps, t)
        new = torch.ones(B, N, dtype=torch.bool)
        if carry is not None:            # the elites replace slots 0..E'-1 (step 2)
            src, keep = carry
            new = ~keep
            m = keep[..., None, None]
            y1 = torch.where(m, out[-1][0][ar, src], y1)
            traj = torch.where(m, out[-1][1][ar, src], traj)
            a_hat = torch.where(m, out[-1][2][ar, src], a_hat)
        r = critic(a_hat, cache.wbar)
        out.append((y1, traj, a_hat, r, anchors, eps, new))
        if t < rounds - 1:
            rn = r.detach().double().numpy()
            idx = np.zeros((B, N), dtype=np.int64)
            src, keep = np.zeros((B, N), dtype=np.int64), np.zeros((B, N), dtype=bool)
            for b in range(B):
                front = pareto.pareto_front(pareto.non_dominated_sort(rn[b]))
                crowd = pareto.crowding_distance(rn[b][front])
                s = pareto.weighted_scores(rn[b][front], wb[b]) if elitist else None
                g, _ = pareto.sample_guidance(front, crowd, M, N, int(seeds[b]), t, cfg.tau, s, cfg.tau_preference)
                if elitist:
                    el, _ = pareto.elites(rn[b], front, wn[b], cfg.n_elite)
                    e = len(el)
                    idx[b] = np.concatenate([el, g[np.arange(N - e) % M]])
                    src[b, :e], keep[b, :e] = el, True
                else:
                    idx[b] = g[np.arange(N) % M]                  # slot n takes g[n mod M]
            carry = (torch.from_numpy(src), torch.from_numpy(keep)) if elitist else None
            anchors = torch.gather(traj, 1, torch.from_numpy(idx)[:, :, None, None].expand(B, N, P, 3))
    return out


def traj_l1(a, b):
    """Mean L1 over poses of x, y and 5 x heading (metric), broadcast -> [...]."""
    d = (a - b).abs()
    return (d[..., 0] + d[..., 1] + W["heading"] * d[..., 2]).mean(-1)


def _steps(x):
    """[..., P, 3] poses -> [..., P, 3] their differences, the first from the ego's pose (0, 0, 0)."""
    import torch
    x = torch.cat([torch.zeros_like(x[..., :1, :]), x], -2)
    return x[..., 1:, :] - x[..., :-1, :]


def near_speed_l1(a, b, n: int = 2):
    """Mean L1 (m/s, x and y summed) of the first n half-second velocities, from the ego's pose
    (0, 0, 0) -> [...]. The closed loop's tracker (closed_loop.Tracker) follows a plan's speed
    0.6 to 0.8 s ahead and replans every 0.2 s, so a plan that is 0.5 m/s slow there slows the
    car by that at every step; in traj_l1 that error is 0.25 m at one pose of eight, which the
    imitation term barely sees (README §16a, "Why v7 was slow")."""
    return ((_steps(a)[..., :n, :2] - _steps(b)[..., :n, :2]) / DT).abs().sum(-1).mean(-1)


def shape_l1(a, b):
    """Mean L1 of the motion's shape, from the ego's pose (0, 0, 0): second differences of x, y
    (accelerations) and first differences of heading (yaw rates, x 5) -> [...]. Comfort is a
    threshold on exactly these, so a refinement that lands near its target with a jerky error
    loses C (models/eval: a round's refinements moved towards the expert and still scored worse)."""
    def diffs(x):
        d1 = _steps(x)
        return d1[..., 1:, :2] - d1[..., :-1, :2], d1[..., 2]
    (aa, ha), (ab, hb) = diffs(a), diffs(b)
    return (aa - ab).abs().sum(-1).mean(-1) + W["heading"] * (ha - hb).abs().mean(-1)


def weighted_logit(r, w):
    """sum_i w_i logit(r_i): the critic's preference score before the sigmoid."""
    import torch
    return (torch.logit(r.clamp(1e-6, 1 - 1e-6)) * w[:, None, :]).sum(-1)


def improvement_targets(anchors, batch, min_gain: float = 0.02, floor: float = 0.0):
    """Per refined slot, the proposal nearest to its anchor among those whose preference utility
    (expert.preferred's PDMS + caution(w) x margin) beats the anchor's by min_gain; the anchor
    itself when none does. Rounds t >= 1 so learn a local improvement step, not a jump."""
    import torch
    props, pu, scenes, wbar = batch["props"], batch["prop_u"], batch["scenes"], batch["wbar"]
    out = anchors.clone()
    a_np = anchors.double().numpy()
    for b, sc in enumerate(scenes):
        sa = scorer.score(sc, a_np[b])
        ua = sa["PDMS"] + expert.caution(wbar[b], floor) * scorer.margin(sc, a_np[b])
        d = traj_l1(anchors[b][:, None], props[b][None])          # [N, n_props]
        better = torch.from_numpy(pu[b][None, :] > ua[:, None] + min_gain)
        d = torch.where(better, d, torch.full_like(d, float("inf")))
        j = d.argmin(1)
        ok = better.any(1)
        out[b][ok] = props[b][j[ok]]
    return out


def actor_loss(actor, critic, ref, cache, batch, vocab, args, gen, full: bool):
    import torch
    expert = batch["target"]                      # the preference-conditioned expert plan
    rounds = rollout(actor, critic, cache, vocab, batch["K"], args.guidance, gen, batch["seed"], batch["w"])
    wbar = cache.wbar
    terms = {"imit": 0.0, "cls": 0.0, "div": 0.0, "adv": 0.0, "kl": 0.0}
    for t, (y1, traj, a_hat, r, anchors, _, new) in enumerate(rounds):
        # the positive: nearest anchor in round 0 (each anchor learns a mode), nearest candidate later
        key = anchors if t == 0 else traj
        n_star = traj_l1(key.detach(), expert[:, None]).argmin(1)
        pick = lambda x: x[torch.arange(len(x)), n_star]  # noqa: E731
        terms["imit"] = terms["imit"] + traj_l1(pick(traj), expert).mean() \
            + W["y1"] * traj_l1(actor.poses.denorm(pick(y1)), expert).mean()
        if args.near_speed_weight:
            terms["imit"] = terms["imit"] + args.near_speed_weight * near_speed_l1(pick(traj), expert).mean()
        if t > 0:   # refinement: each refined slot takes a step from its anchor towards the expert
            if args.refine_target == "improve":  # the nearest proposal that is better than the anchor
                step = improvement_targets(anchors.detach(), batch, floor=args.caution_floor)
            elif args.refine_step == 1.0:         # the expert itself, bit for bit (stage 1's recipe)
                step = expert[:, None]
            else:
                step = anchors.detach() + args.refine_step * (expert[:, None] - anchors.detach())
            fresh = new.to(traj.dtype)
            miss = traj_l1(traj, step) + args.refine_smooth * shape_l1(traj, step)
            terms["imit"] = terms["imit"] + args.refine_weight * (miss * fresh).sum() / fresh.sum()
        if full:
            terms["cls"] = terms["cls"] + torch.nn.functional.cross_entropy(weighted_logit(r, wbar), n_star)
            fresh = new.to(r.dtype)
            scale = 1.0 if t == 0 else args.adv_refined
            terms["adv"] = terms["adv"] - scale * ((r * wbar[:, None, :]).sum(-1) * fresh).sum() / fresh.sum()
    traj0 = rounds[0][1]
    dist = (traj0[:, :, None, :, :2] - traj0[:, None, :, :, :2]).norm(dim=-1).mean(-1)   # [B, N, N]
    N = dist.shape[1]
    off = ~torch.eye(N, dtype=torch.bool)
    terms["div"] = torch.exp(-dist[:, off] / 2.0).mean()
    if full and ref is not None:
        with torch.no_grad():                       # the reference on round 0's anchors and noise
            _, theirs, _ = ref.propose(ref.encode_scene(batch["ego"], batch["hist"], batch["img"], wbar),
                                       rounds[0][4], rounds[0][5], 0)
        terms["kl"] = ((traj0 - theirs) ** 2).sum(-1).mean() / 2            # Gaussians of scale 1 m
    loss = (W["traj"] * terms["imit"] + W["cls"] * terms["cls"] + W["div"] * terms["div"]
            + W["adv"] * terms["adv"] + W["kl"] * terms["kl"])
    return loss, {k: float(v) for k, v in terms.items()}


def safety_weights(target, safety_weight: float):
    """The critic's BCE weights: the safety terms' failures (NC or TTC = 0) are rare, so
    --safety-weight weighs those entries up; every other entry weighs 1."""
    import torch
    weight = torch.ones_like(target)
    weight[..., [0, 3]] += (safety_weight - 1.0) * (target[..., [0, 3]] < 0.5).float()
    return weight


def critic_loss(actor, critic, scenes, cache, batch, vocab, args, gen):
    """BCE on the true sub-scores + a listwise (ListNet) ranking term over each scene's candidates
    of every round, by wbar . (true sub-scores) + the adversarial alignment."""
    import torch
    with torch.no_grad():
        rounds = rollout(actor, critic, cache, vocab, batch["K"], args.guidance, gen, batch["seed"], batch["w"])
    wbar = cache.wbar
    a_hat = torch.cat([x[2] for x in rounds], 1)                       # [B, rounds N, P, d]
    traj = torch.cat([x[1] for x in rounds], 1).double().numpy()
    scores = [scorer.score(sc, traj[b], headway=args.headway_ttc) for b, sc in enumerate(scenes)]
    target = torch.from_numpy(np.stack([np.stack([s[k] for k in SUB], -1) for s in scores])).float()
    r = critic(a_hat.detach(), wbar)
    bce = torch.nn.functional.binary_cross_entropy(r, target, weight=safety_weights(target, args.safety_weight))
    u_true = (target * wbar[:, None]).sum(-1) / LIST_T
    u_pred = (r * wbar[:, None]).sum(-1) / LIST_T
    rank = -(torch.softmax(u_true, -1) * torch.log_softmax(u_pred, -1)).sum(-1).mean()
    with torch.no_grad():
        eps = torch.randn(len(scenes), 1, actor.cfg.n_poses, 3, generator=gen)
        _, _, a_exp = actor.propose(cache, batch["target"][:, None], eps, 0)
    r_exp = critic(a_exp, wbar)
    adv = (r * wbar[:, None]).sum(-1).mean() - (r_exp * wbar[:, None]).sum(-1).mean()
    return bce + args.rank_weight * rank + W["adv_critic"] * adv, {
        "bce": float(bce), "rank": float(rank), "adv_critic": float(adv),
        "target_pdms": float(np.mean([s["PDMS"] for s in scores]))}


# --- evaluation through the contract's planner ---------------------------------------------

def evaluate(actor, critic, scenes, arrays, K: int = 2, M: int = 4, preset: str = "balanced") -> dict:
    """The README §6 planner (float32, seed = scene index) on scenes; mean sub-scores of its answers."""
    import torch

    from .planner import Request, plan
    reqs = [Request(arrays["ego_status"][i], arrays["history"][i], arrays["image_features"][i],
                    np.array(PRESETS[preset], np.float32), K, M, i) for i in range(len(scenes))]
    res = plan(actor, critic, reqs, dtype=torch.float32, trace=False)
    s = [scorer.score(sc, r.trajectory) for sc, r in zip(scenes, res)]
    return {k: float(np.mean([x[k] for x in s])) for k in SUB + ("PDMS",)}


def plot(rows, path: Path, ref_lines: dict):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ep = [r["epoch"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ax[0].plot(ep, [r["imit"] for r in rows], "o-", label="imitation (actor)")
    ax[0].plot(ep, [r["div"] for r in rows], "o-", label="diversity (actor)")
    ax[0].set_xlabel("epoch"), ax[0].set_title("actor losses (actor epochs)"), ax[0].legend()
    ax[1].plot(ep, [r["bce"] for r in rows], "o-", label="BCE (critic)")
    ax[1].plot(ep, [r["adv"] for r in rows], "o-", label="-E[w.r] (actor)")
    ax[1].set_xlabel("epoch"), ax[1].set_title("critic / adversarial"), ax[1].legend()
    ax[2].plot(ep, [r["val_PDMS"] for r in rows], "o-", label="trained, K=2 (planner)")
    for name, v in ref_lines.items():
        ax[2].axhline(v, ls="--", color="gray" if name == "constant velocity" else "green", label=name)
    ax[2].set_xlabel("epoch"), ax[2].set_title("validation PDMS"), ax[2].legend(), ax[2].set_ylim(0, 1)
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="demo-coarse")
    ap.add_argument("--out", type=Path, default=ROOT / "demo-v4")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--data", choices=("world", "highway"), default="world",
                    help="training scenes: the synthetic world, or highway-env episodes (highway_data.py)")
    ap.add_argument("--train", type=int, default=6000)
    ap.add_argument("--val", type=int, default=200)
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--cycle", type=int, default=5, help="epochs per generator/critic cycle (paper: 5)")
    ap.add_argument("--steps", type=int, default=0, help="steps per epoch (0: one pass over --train)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=0,
                    help="largest K drawn per batch (uniform in 1..rounds; 0: the manifest's max_iterations)")
    ap.add_argument("--guidance", type=int, default=4)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init", type=Path, help="fine-tune this model folder (every cycle has all loss terms)")
    ap.add_argument("--refit-vocabulary", action="store_true",
                    help="with --init: the anchors become the k-means of this run's training experts")
    ap.add_argument("--refine-step", type=float, default=1.0,
                    help="rounds t >= 1 pull each refined slot to its anchor moved this far towards the expert")
    ap.add_argument("--refine-weight", type=float, default=0.5)
    ap.add_argument("--refine-smooth", type=float, default=0.0,
                    help="weight of the refined slots' shape term (shape_l1: accelerations, yaw rates)")
    ap.add_argument("--refine-target", choices=("step", "improve"), default="step",
                    help="rounds t >= 1: 'step' towards the expert, or 'improve': the nearest better proposal")
    ap.add_argument("--adv-refined", type=float, default=1.0,
                    help="scale of the adversarial term -E[wbar . r] on the refined slots of rounds t >= 1")
    ap.add_argument("--near-speed-weight", type=float, default=0.0,
                    help="weight of the plans' first-second velocities against the expert's (near_speed_l1)")
    ap.add_argument("--caution-floor", type=float, default=0.0,
                    help="the imitation target's time-margin weight for every preference (expert.caution)")
    ap.add_argument("--dagger", type=Path, help="with --data highway: add scenes of episodes this model drives")
    ap.add_argument("--dagger-scenes", type=int, default=2000)
    ap.add_argument("--safety-weight", type=float, default=1.0,
                    help="critic BCE weight of an NC or TTC failure (1: unweighted)")
    ap.add_argument("--headway-ttc", action="store_true",
                    help="the critic's TTC label also fails on a time headway under 1 s (scorer.score headway)")
    ap.add_argument("--critic-only", action="store_true", help="train only the critic (a last APO critic cycle)")
    ap.add_argument("--min-rounds", type=int, default=1, help="smallest K drawn per batch")
    ap.add_argument("--rank-weight", type=float, default=W["rank"], help="weight of the listwise critic loss")
    ap.add_argument("--stop-after", type=int, default=0,
                    help="stop after this epoch (the schedule still spans --epochs; 0: run them all)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from . import export
    from .actor import Actor
    from .critic import Critic
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    served = CONFIGS[args.config]
    # Training and its validation run format 2's loop (rollout() has no steps); the served steps
    # of README §6 step 2 were chosen on validation worlds after training and are only written
    # to the exported manifest, so the seeded command still makes the committed weights.
    cfg = dataclasses.replace(served, elite_step=0.0, offspring_step=1.0)
    assert (cfg.n_image_tokens, cfg.d_image) == (features.N_TOKENS, features.D_FEATURE)

    t0 = time.time()
    train_scenes, tr = dataset("train", args.train, args.workers, args.cache, args.data)
    val_scenes, va = dataset("val", args.val, args.workers, args.cache, args.data)
    if args.dagger is not None:          # DAgger: add the states the model visits when it drives
        d_scenes, da = dataset("dagger", args.dagger_scenes, args.workers, args.cache, "highway", args.dagger)
        train_scenes = train_scenes + d_scenes
        tr = {k: np.concatenate([tr[k], da[k]]) for k in tr}
        print(f"{len(d_scenes)} scenes driven by {args.dagger} added (DAgger)")
    cv = np.mean([scorer.score(s, constant_velocity(s))["PDMS"] for s in val_scenes])
    ex = np.mean([scorer.score(s, s.expert)["PDMS"] for s in val_scenes])
    print(f"data ready in {time.time() - t0:.0f} s; val PDMS: expert {ex:.3f}, constant velocity {cv:.3f}")

    if args.init is not None:                     # fine-tune: start from a model folder
        actor, critic, _ = export.load(args.init)
        actor.cfg = dataclasses.replace(actor.cfg, elite_step=0.0, offspring_step=1.0)
        actor.train(), critic.train()
        if args.refit_vocabulary:          # another world's speeds need other anchors (highway-env)
            with torch.no_grad():
                actor.anchors.copy_(torch.from_numpy(kmeans_anchors(tr["expert"], cfg.n_candidates, args.seed)))
    else:
        actor, critic = Actor(cfg), Critic(cfg)
        vocab_np = kmeans_anchors(tr["expert"], cfg.n_candidates, args.seed)
        actor.anchors.copy_(torch.from_numpy(vocab_np))
    vocab = actor.anchors[None]
    opt_a = torch.optim.AdamW(actor.parameters(), lr=args.lr, weight_decay=1e-4)
    opt_c = torch.optim.AdamW(critic.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.steps or len(train_scenes) // args.batch
    total = {"actor": 0, "critic": 0}
    for e in range(args.epochs):
        total["critic" if args.critic_only or (e // args.cycle) % 2 else "actor"] += steps
    sched = {k: torch.optim.lr_scheduler.LambdaLR(o, lambda i, n=max(total[k], 1): 0.5 * (1 + math.cos(math.pi * min(i / n, 1))))
             for k, o in (("actor", opt_a), ("critic", opt_c))}
    presets = np.array([PRESETS[k] for k in ("conservative", "balanced", "aggressive", "comfort")])
    gen = torch.Generator().manual_seed(args.seed)
    order_rng = np.random.default_rng(args.seed)
    tensors = {"ego": torch.from_numpy(tr["ego_status"]), "hist": torch.from_numpy(tr["history"]),
               "img": torch.from_numpy(tr["image_features"]), "expert": torch.from_numpy(tr["expert"])}
    k_max = args.rounds or cfg.max_iterations
    args.log_dir.mkdir(parents=True, exist_ok=True)
    log_path = args.log_dir / f"{cfg.name}_log.csv"
    rows, ref, best = [], None, (-1.0, 0)
    for epoch in range(args.stop_after or args.epochs):
        cycle = epoch // args.cycle
        phase = "critic" if args.critic_only else ("actor" if cycle % 2 == 0 else "critic")
        full = cycle > 0 or args.init is not None
        if phase == "actor" and epoch % args.cycle == 0 and full:
            ref = copy.deepcopy(actor).eval()                 # pi_ref: the actor at the cycle's start
            for p in ref.parameters():
                p.requires_grad_(False)
        actor.train(phase == "actor"), critic.train(phase == "critic")
        for p in actor.parameters():
            p.requires_grad_(phase == "actor")
        for p in critic.parameters():
            p.requires_grad_(phase == "critic")
        perm = order_rng.permutation(len(train_scenes))
        sums, t_ep = {}, time.time()
        bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{args.epochs} {phase}", leave=False)
        for step in bar:
            idx = perm[(step * args.batch) % len(perm):][:args.batch]
            if len(idx) < args.batch:
                idx = order_rng.choice(len(perm), args.batch, replace=False)
            batch = {k: v[idx] for k, v in tensors.items()}
            batch["seed"] = order_rng.integers(0, 2 ** 63, len(idx), dtype=np.uint64)
            # preferences: half presets, half Dirichlet(1) over the simplex; K uniform in 1..k_max
            w = order_rng.dirichlet(np.ones(5), len(idx))
            use_preset = order_rng.random(len(idx)) < 0.5
            w[use_preset] = presets[order_rng.integers(0, 4, use_preset.sum())]
            wbar = cfg.preference_bar(w)
            batch["w"] = torch.from_numpy(w.astype(np.float32))
            batch["K"] = int(order_rng.integers(args.min_rounds, k_max + 1))
            pick = expert.preferred(tr["prop_score"][idx, :, 0], tr["prop_score"][idx, :, 1],
                                    tr["prop_score"][idx, :, 2], wbar, args.caution_floor)
            batch["target"] = torch.from_numpy(tr["proposals"][idx, pick])
            if args.refine_target == "improve":
                ps = tr["prop_score"][idx]
                batch["props"] = torch.from_numpy(tr["proposals"][idx])
                batch["prop_u"] = ps[:, :, 0] + expert.caution(wbar, args.caution_floor)[:, None] * ps[:, :, 2]
                batch["scenes"] = [train_scenes[i] for i in idx]
                batch["wbar"] = wbar
            if phase == "actor":
                cache = actor.encode_scene(batch["ego"], batch["hist"], batch["img"], torch.from_numpy(wbar))
                loss, terms = actor_loss(actor, critic, ref, cache, batch, vocab, args, gen, full)
                opt_a.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
                opt_a.step(), sched["actor"].step()
            else:
                with torch.no_grad():
                    cache = actor.encode_scene(batch["ego"], batch["hist"], batch["img"], torch.from_numpy(wbar))
                loss, terms = critic_loss(actor, critic, [train_scenes[i] for i in idx], cache, batch, vocab, args, gen)
                opt_c.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(critic.parameters(), 1.0)
                opt_c.step(), sched["critic"].step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.set_postfix(loss=f"{float(loss):.3f}")
        actor.eval(), critic.eval()
        val = evaluate(actor, critic, val_scenes, va)
        row = {"epoch": epoch + 1, "phase": phase, "seconds": round(time.time() - t_ep, 1),
               **{k: "" for k in ("imit", "cls", "div", "adv", "kl", "bce", "rank", "adv_critic", "target_pdms")},
               **{k: round(v / steps, 5) for k, v in sums.items()},
               **{f"val_{k}": round(v, 4) for k, v in val.items()}}
        rows.append(row)
        print(f"epoch {epoch + 1} {phase}: " + " ".join(f"{k}={v}" for k, v in row.items() if k not in ("epoch", "phase") and v != ""), flush=True)
        with open(log_path, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(rows[0]))
            wr.writeheader()
            wr.writerows(rows)
        if val["PDMS"] >= best[0]:                             # keep the best validation epoch
            best = (val["PDMS"], epoch + 1)
            export.save(actor, critic, served, args.out)
        plot([{k: (v if v != "" else np.nan) for k, v in r.items()} for r in rows],
             args.log_dir / f"{cfg.name}_curve.png", {"expert": ex, "constant velocity": cv})
    print(f"done in {time.time() - t0:.0f} s: {args.out} (epoch {best[1]}, val PDMS {best[0]:.4f}), {log_path}")


if __name__ == "__main__":
    main()
