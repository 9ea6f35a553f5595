"""Stage 4 of the demo (issue 34, README §5b, §17): the gather critic, trained on what the loop
asks it to rank.

The coarse demo's actor is kept, its `image_proj` widened with zero columns for the fine
features (so it proposes exactly what it proposed before); the critic keeps the pooled critic's
weights and adds the gather branch. Training data are the candidates of every round of the
served loop (K = 4, near copies included: the elites' refinements and the guidance draws'
siblings are the hard negatives), labelled by the scorer's true sub-scores. Two passes: the
first on the loop driven by the pooled critic, the second adds the loop driven by the critic of
the first pass (the candidates it will meet when it drives the loop itself).

    python -m evadrive.train_critic --init models/previous/demo-v4 --out models/demo   # ~20 min, 2 cores
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch

from evadrive.contract import export
from evadrive.world import scorer
from evadrive.contract.actor import Actor
from evadrive.contract.config import CONFIGS, HIGHWAY_GATHER, PRESETS
from evadrive.contract.critic import Critic
from evadrive.evaluate.scores import _auc
from evadrive.contract.planner import Request, critic_scene, plan

ROOT = Path(__file__).resolve().parents[2]
SUB = scorer.SUBSCORES
K_TRAIN = 4
LIST_T = 0.05


def worlds(split: str, n: int, cache: Path, workers: int = 2, data: str = "world"):
    """World scenes 0..n-1 of split with their fine features (the evaluation's cache), or
    (data "highway") the first n scenes of highway-env episodes with theirs."""
    if data == "highway":
        from evadrive.highway.data import fine_worlds
        return fine_worlds(split, n, workers, cache)
    from evadrive.evaluate.run import held_out
    return held_out(n, split, workers, cache)


def preferences(n: int, seed: int) -> np.ndarray:
    """Half presets, half Dirichlet(1) draws (the training mix of README §17)."""
    g = np.random.default_rng(seed)
    w = g.dirichlet(np.ones(5), n).astype(np.float32)
    use = g.random(n) < 0.5
    presets = np.array([PRESETS[k] for k in ("conservative", "balanced", "aggressive", "comfort")], np.float32)
    w[use] = presets[g.integers(0, 4, use.sum())]
    return w


def widened_actor(coarse: Actor, cfg) -> Actor:
    """The coarse actor reading the fine features: image_proj's new columns are zero."""
    actor = Actor(cfg)
    state = coarse.state_dict()
    w = state["image_proj.weight"]
    state["image_proj.weight"] = torch.cat([w, torch.zeros(w.shape[0], cfg.d_image - w.shape[1], dtype=w.dtype)], 1)
    actor.load_state_dict(state)
    return actor.eval()


def initial_critic(pooled: Critic, cfg, seed: int) -> Critic:
    torch.manual_seed(seed)
    critic = Critic(cfg)
    critic.load_state_dict(pooled.state_dict(), strict=False)   # mlp.*, pref_embed.*
    b = critic.gather
    with torch.no_grad():
        torch.nn.init.normal_(b.weight, 0.0, 1.0 / math.sqrt(b.weight.shape[2]))
        torch.nn.init.normal_(b.time_embed, 0.0, 0.1)
        b.out.weight.mul_(0.1), b.traj.weight.mul_(0.1)
    return critic


@torch.no_grad()
def collect(actor, critic, cfg, ws, w, seed0: int, headway: bool = False) -> dict:
    """Every round's candidates of the loop at K = 4 (the network's rows, before the splice),
    their pooled A_hat, the scene inputs and the true sub-scores and PDMS."""
    out = {k: [] for k in ("traj", "v", "labels", "wbar", "ego", "hist", "img")}
    for lo in range(0, len(ws), 64):
        chunk = range(lo, min(len(ws), lo + 64))
        reqs = [Request(ws[i][1]["ego_status"], ws[i][1]["history"], ws[i][1]["image_features"], w[i],
                        K_TRAIN, cfg.default_guidance, seed0 + i) for i in chunk]
        res = plan(actor, critic, reqs, dtype=torch.float32)
        st = lambda k: torch.from_numpy(np.stack([getattr(q, k) for q in reqs]).astype(np.float32))  # noqa: E731
        wbar = torch.from_numpy(np.stack([cfg.preference_bar(q.preference) for q in reqs]))
        cache = actor.encode_scene(st("ego_status"), st("history"), st("image_features"), wbar)
        traj, pooled = [], []
        for t in range(K_TRAIN):
            an = torch.from_numpy(np.stack([r.rounds[t].anchors for r in res]).astype(np.float32))
            eps = torch.from_numpy(np.stack([r.rounds[t].noise for r in res]).astype(np.float32))
            _, tr, a_hat = actor.propose(cache, an, eps, t)
            traj.append(tr.numpy()), pooled.append(a_hat.amax(-2).numpy())
        traj, pooled = np.stack(traj, 1), np.stack(pooled, 1)            # [B, K, N, ...]
        for j, i in enumerate(chunk):
            sc = ws[i][0]
            s = scorer.score(sc, traj[j].reshape(-1, cfg.n_poses, 3), headway=headway)
            out["labels"].append(np.stack([s[k] for k in SUB + ("PDMS",)], -1).reshape(K_TRAIN, -1, 6))
        out["traj"].append(traj), out["v"].append(pooled)
        out["wbar"].append(wbar.numpy()), out["ego"].append(st("ego_status").numpy())
        out["hist"].append(st("history").numpy()), out["img"].append(st("image_features").numpy())
    return {k: np.concatenate(v) if k != "labels" else np.stack(v).astype(np.float32) for k, v in out.items()}


def _tensors(data, idx, actor):
    t = lambda k: torch.from_numpy(data[k][idx])  # noqa: E731
    traj = t("traj").flatten(1, 2)                                 # [B, K N, P, 3]
    inputs = (t("ego"), t("hist"), t("img"))
    return (t("v").flatten(1, 2)[:, :, None, :], t("wbar"), critic_scene(actor, traj, inputs),
            t("labels").flatten(1, 2))


def loss_fn(critic, batch, safety_weight: float, rank_weight: float):
    """BCE on the true sub-scores (safety failures weighed up) + ListNet over the scene's
    candidates of every round by wbar . (true sub-scores), as train.losses.critic_loss."""
    v, wbar, scene, labels = batch
    y = labels[..., :5]
    r = critic(v, wbar, scene)
    weight = torch.ones_like(y)
    weight[..., [0, 3]] += (safety_weight - 1.0) * (y[..., [0, 3]] < 0.5).float()
    bce = torch.nn.functional.binary_cross_entropy(r, y, weight=weight)
    u_true = (y * wbar[:, None]).sum(-1) / LIST_T
    u_pred = (r * wbar[:, None]).sum(-1) / LIST_T
    rank = -(torch.softmax(u_true, -1) * torch.log_softmax(u_pred, -1)).sum(-1).mean()
    return bce + rank_weight * rank, float(bce.detach()), float(rank.detach())


@torch.no_grad()
def auc_table(critic, data, actor) -> dict:
    """{round: {objective: ROC AUC}} of the critic's rewards against pass (sub-score 1)."""
    preds = []
    for lo in range(0, len(data["traj"]), 64):
        idx = np.arange(lo, min(len(data["traj"]), lo + 64))
        v, wbar, scene, _ = _tensors(data, idx, actor)
        preds.append(critic(v, wbar, scene).numpy().reshape(len(idx), K_TRAIN, -1, 5))
    p = np.concatenate(preds)
    lab = data["labels"]
    return {t + 1: {name: _auc([(p[s, t, :, o], lab[s, t, :, o] >= 1 - 1e-9) for s in range(len(p))])
                    for o, name in enumerate(SUB)} for t in range(K_TRAIN)}


def fit(critic, data, actor, epochs, lr, seed, log, tag, val, rows, batch=32, safety_weight=4.0,
        rank_weight=0.1):
    g = np.random.default_rng(seed)
    opt = torch.optim.Adam(critic.parameters(), lr=lr)
    steps = max(1, len(data["traj"]) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * steps)
    for ep in range(epochs):
        critic.train()
        perm = g.permutation(len(data["traj"]))
        tot = np.zeros(3)
        for b in range(steps):
            loss, bce, rank = loss_fn(critic, _tensors(data, perm[b * batch:(b + 1) * batch], actor),
                                      safety_weight, rank_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += (float(loss.detach()), bce, rank)
        critic.eval()
        auc = auc_table(critic, val, actor)
        row = {"pass": tag, "epoch": ep + 1, "loss": tot[0] / steps, "bce": tot[1] / steps, "rank": tot[2] / steps,
               **{f"auc_r{t}_{o}": auc[t][o] for t in auc for o in SUB}}
        rows.append(row)
        log(f"{tag} epoch {ep + 1}/{epochs} loss {row['loss']:.4f} round-1 AUC "
            + " ".join(f"{o} {auc[1][o]:.3f}" for o in SUB) + "  min later "
            + f"{min(auc[t][o] for t in auc if t > 1 for o in SUB):.3f}")
    return critic


def pdms(actor, critic, cfg, ws, K: int, seeds=(1,), preset: str = "balanced") -> np.ndarray:
    """[scenes, seeds] true PDMS of the planner's answers (the README §6 loop, float32)."""
    out = np.zeros((len(ws), len(seeds)))
    w = np.array(PRESETS[preset], np.float32)
    for j, seed in enumerate(seeds):
        reqs = [Request(f["ego_status"], f["history"], f["image_features"], w, K, cfg.default_guidance,
                        seed * 100_000 + i) for i, (_, f) in enumerate(ws)]
        for i, r in enumerate(plan(actor, critic, reqs, dtype=torch.float32, trace=False)):
            out[i, j] = scorer.score(ws[i][0], r.trajectory)["PDMS"]
    return out


def plot(rows, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    x = np.arange(1, len(rows) + 1)
    ax[0].plot(x, [r["loss"] for r in rows], label="loss")
    ax[0].plot(x, [r["bce"] for r in rows], label="BCE")
    ax[0].set_xlabel("epoch (both passes)"), ax[0].legend(), ax[0].set_title("training loss")
    for o in SUB:
        ax[1].plot(x, [r[f"auc_r1_{o}"] for r in rows], label=f"{o} round 1")
    ax[1].set_ylim(0.5, 1.0), ax[1].set_xlabel("epoch (both passes)"), ax[1].legend(fontsize=7)
    ax[1].set_title("validation AUC (loop candidates)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=("demo", "highway-gather"), default="demo",
                    help="the gather model made (highway-gather: tried, not shipped; models/eval/README.md)")
    ap.add_argument("--data", choices=("world", "highway"), default="world",
                    help="training scenes: the synthetic world, or highway-env episodes (fine inputs)")
    ap.add_argument("--headway-ttc", action="store_true",
                    help="the TTC label also fails on a time headway under 1 s (the highway model's labels)")
    ap.add_argument("--init", type=Path, default=ROOT / "previous" / "demo-v4", help="the coarse model (actor and pooled critic)")
    ap.add_argument("--out", type=Path, default=ROOT / "demo")
    ap.add_argument("--train", type=int, default=4000)
    ap.add_argument("--val", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=14)
    ap.add_argument("--epochs2", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--elite-step", type=float, default=None, help="the served steps (default: the demo config's)")
    ap.add_argument("--offspring-step", type=float, default=None)
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    t0 = time.time()
    log = lambda m: print(f"[{time.time() - t0:7.1f}s] {m}", flush=True)  # noqa: E731
    cfg = CONFIGS["demo"] if a.config == "demo" else HIGHWAY_GATHER
    cfg = dataclasses.replace(cfg, elite_step=cfg.elite_step if a.elite_step is None else a.elite_step,
                              offspring_step=cfg.offspring_step if a.offspring_step is None else a.offspring_step)
    coarse_actor, pooled, _ = export.load(a.init)
    actor = widened_actor(coarse_actor, cfg)
    critic = initial_critic(pooled, cfg, a.seed)
    pooled_cfg = dataclasses.replace(cfg, critic=None)
    pooled_view = Critic(pooled_cfg)
    pooled_view.load_state_dict(pooled.state_dict())
    tr_w, va_w = worlds("train", a.train, a.cache, data=a.data), worlds("val", a.val, a.cache, data=a.data)
    log(f"worlds: {len(tr_w)} train, {len(va_w)} val")
    w_tr, w_va = preferences(a.train, a.seed + 10), preferences(a.val, a.seed + 20)
    # pass 1: the loop as the pooled critic drives it
    d1 = collect(actor, pooled_view, cfg, tr_w, w_tr, 1_000_000, a.headway_ttc)
    v1 = collect(actor, pooled_view, cfg, va_w, w_va, 2_000_000, a.headway_ttc)
    log(f"pass 1 data: {d1['traj'].shape[0]} scenes x {d1['traj'].shape[1] * d1['traj'].shape[2]} candidates")
    rows = []
    fit(critic, d1, actor, a.epochs, a.lr, a.seed, log, "pass1", v1, rows)
    # pass 2: add the loop the new critic drives (what it will be asked to rank when served)
    d2 = collect(actor, critic, cfg, tr_w, w_tr, 3_000_000, a.headway_ttc)
    v2 = collect(actor, critic, cfg, va_w, w_va, 4_000_000, a.headway_ttc)
    log(f"pass 2 data collected; mean true PDMS of its candidates {d2['labels'][..., 5].mean():.3f}")
    both = {k: np.concatenate([d1[k], d2[k]]) for k in d1}
    fit(critic, both, actor, a.epochs2, a.lr / 2, a.seed + 1, log, "pass2", v2, rows)
    export.save(actor, critic, cfg, a.out)
    log(f"saved {a.out} ({export.model_version(a.out)})")
    a.log_dir.mkdir(parents=True, exist_ok=True)
    with open(a.log_dir / f"{cfg.name}_critic_log.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    plot(rows, a.log_dir / f"{cfg.name}_critic_curve.png")
    log("done")


if __name__ == "__main__":
    main()
