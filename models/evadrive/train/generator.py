"""Stage 5 of the demo (issue 34, README §17): the generator's refinement rounds trained to
improve the plans they refine, then a critic step on the loop the new generator drives.

Why: after stage 4 the critic ranks well, but a round's refinements scored below the front
members they refine (models/eval/EVAL.md, "What a round adds"), so K = 2 had nothing better to
pick. Generator step: the served loop runs on the training worlds (traced, K = `--rounds`); for
every slot refined in a round t >= 1, the target is the best variant of its anchor by the true
scorer (train.refine_targets, a local search), and the actor is trained to map (anchor, noise,
t) to it (L1 + shape distance), while round 0 is held to what the stage-4 actor proposed (apo's
KL of fixed-scale Gaussians). `--passes` > 1 re-collects the loop with the actor just trained
(its own round-t plans as the next round's anchors, DAgger-style). Critic step: the critic is
fine-tuned (train.critic.fit) on every round's candidates of the loop the new actor drives.

Tried first and dropped: the critic's own gradient (max E[wbar . r] through the frozen gather
critic, in a trust region): the critic's reward rose and the true K = 2 - K = 1 did not
(models/eval/README.md, issue 34; evadrive/train/README.md, stage 5).

    python -m evadrive.train_generator --init models/previous/demo-v5 --out models/demo   # ~27 min, 2 cores
"""
from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import numpy as np
import torch

from evadrive.contract import export
from evadrive.contract.planner import Request, plan
from evadrive.evaluate.scores import paired_ci
from evadrive.train import critic as critic_stage
from evadrive.train import refine_targets
from evadrive.train.losses import shape_l1, traj_l1

ROOT = Path(__file__).resolve().parents[2]


def stack(ws, idx):
    """The scene inputs of worlds ws[idx] as float32 tensors (ego, history, image features)."""
    return tuple(torch.from_numpy(np.stack([ws[i][1][k] for i in idx]).astype(np.float32))
                 for k in ("ego_status", "history", "image_features"))


@torch.no_grad()
def collect(actor, critic, ws, w, K: int, seed0: int) -> dict:
    """Rows (world, round t >= 1) of the traced loop at K rounds: the round's anchors and
    noise, each refined slot's local-search target, which slots are refined, and round 0's
    noise and candidates (what `hold` keeps)."""
    cfg = actor.cfg
    rows = {k: [] for k in ("world", "t", "wbar", "anchors", "noise", "target", "fresh", "noise0", "cand0", "gain")}
    for lo in range(0, len(ws), 64):
        chunk = range(lo, min(len(ws), lo + 64))
        reqs = [Request(ws[i][1]["ego_status"], ws[i][1]["history"], ws[i][1]["image_features"], w[i], K,
                        cfg.default_guidance, seed0 + i) for i in chunk]
        for i, res in zip(chunk, plan(actor, critic, reqs, dtype=torch.float32)):
            wbar = cfg.preference_bar(w[i])
            for t in range(1, K):
                rd, e = res.rounds[t], len(res.rounds[t - 1].elites)
                uniq, inv = np.unique(rd.anchors[e:].reshape(-1, cfg.n_poses * 3), axis=0, return_inverse=True)
                tg, gain = refine_targets.targets(ws[i][0], uniq.reshape(-1, cfg.n_poses, 3), wbar)
                target = rd.anchors.copy()
                target[e:] = tg[inv.reshape(-1)]
                fresh = np.arange(cfg.n_candidates) >= e
                for k, v in (("world", i), ("t", t), ("wbar", wbar), ("anchors", rd.anchors), ("noise", rd.noise),
                             ("target", target), ("fresh", fresh), ("noise0", res.rounds[0].noise),
                             ("cand0", res.rounds[0].candidates), ("gain", gain.mean())):
                    rows[k].append(v)
    return {k: np.stack(v) for k, v in rows.items()}


def step_loss(actor, vocab, ws, d, idx, a):
    """The refined slots' distance to their targets + round 0 held to the stage-4 actor."""
    t_ = lambda k: torch.from_numpy(np.asarray(d[k][idx], np.float32))  # noqa: E731
    inputs = stack(ws, d["world"][idx])
    wbar = t_("wbar")
    cache = actor.encode_scene(*inputs, wbar)
    miss = 0.0
    for t in np.unique(d["t"][idx]):
        sel = np.flatnonzero(d["t"][idx] == t)
        sub = cache.select(torch.from_numpy(sel))
        _, traj, _ = actor.propose(sub, t_("anchors")[sel], t_("noise")[sel], int(t))
        target, fresh = t_("target")[sel], t_("fresh")[sel]
        d_ = traj_l1(traj, target) + a.shape_weight * shape_l1(traj, target)
        miss = miss + (d_ * fresh).sum() / fresh.sum().clamp(min=1) * len(sel) / len(idx)
    _, traj0, _ = actor.propose(cache, vocab.expand(len(idx), -1, -1, -1), t_("noise0"), 0)
    hold = ((traj0 - t_("cand0")) ** 2).sum(-1).mean() / 2
    return miss + a.hold * hold, {"miss": float(miss.detach()), "hold": float(hold.detach())}


def k_gain(actor, critic, ws, seeds=(1,)) -> dict:
    """Mean true PDMS at K = 1 and 2 (balanced, the contract's planner) and the paired K2 - K1."""
    actor.eval()
    p1 = critic_stage.pdms(actor, critic, actor.cfg, ws, 1, seeds)
    p2 = critic_stage.pdms(actor, critic, actor.cfg, ws, 2, seeds)
    return {"K1": float(p1.mean()), "K2": float(p2.mean()), "K2-K1": paired_ci(p2, p1)}


def train_generator(actor, d, tr_w, va_w, critic, a, log, rows, tag):
    opt = torch.optim.AdamW(actor.parameters(), lr=a.lr, weight_decay=1e-4)
    steps = max(1, len(d["world"]) // a.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, a.lr, total_steps=a.gen_epochs * steps)
    g = np.random.default_rng(a.seed)
    vocab = actor.anchors[None].detach()
    for ep in range(a.gen_epochs):
        actor.train()
        perm, sums, t0 = g.permutation(len(d["world"])), {}, time.time()
        for b in range(steps):
            loss, terms = step_loss(actor, vocab, tr_w, d, perm[b * a.batch:(b + 1) * a.batch], a)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            opt.step(), sched.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v / steps
        val = k_gain(actor, critic, va_w)
        rows.append({"stage": tag, "epoch": ep + 1, "seconds": round(time.time() - t0, 1), **sums,
                     "val_K1": val["K1"], "val_K2": val["K2"], "val_K2-K1": val["K2-K1"][0]})
        log(f"{tag} epoch {ep + 1}/{a.gen_epochs} " + " ".join(f"{k} {v:.4f}" for k, v in sums.items())
            + f"  val K1 {val['K1']:.4f} K2 {val['K2']:.4f} K2-K1 {val['K2-K1'][0]:+.4f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--init", type=Path, default=ROOT / "previous" / "demo-v5", help="stage 4's model (the gather critic)")
    ap.add_argument("--out", type=Path, default=ROOT / "demo")
    ap.add_argument("--train", type=int, default=4000)
    ap.add_argument("--val", type=int, default=400)
    ap.add_argument("--rounds", type=int, default=3, help="K of the traced loop (rounds 1..K-1 are trained)")
    ap.add_argument("--passes", type=int, default=2, help="collect-and-train passes of the generator")
    ap.add_argument("--gen-epochs", type=int, default=6)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--lr", type=float, default=2e-4, help="peak of the one-cycle schedule (5e-4 let round 0 drift)")
    ap.add_argument("--shape-weight", type=float, default=1.0, help="shape_l1's weight beside the L1")
    ap.add_argument("--hold", type=float, default=3.0, help="weight of round 0's distance to the stage-4 actor")
    ap.add_argument("--critic-epochs", type=int, default=6, help="critic step after the generator (0: none)")
    ap.add_argument("--critic-lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    t0 = time.time()
    log = lambda m: print(f"[{time.time() - t0:7.1f}s] {m}", flush=True)  # noqa: E731
    actor, critic, cfg = export.load(a.init)
    for p in critic.parameters():
        p.requires_grad_(False)
    tr_w, va_w = critic_stage.worlds("train", a.train, a.cache), critic_stage.worlds("val", a.val, a.cache)
    rows = []
    val = k_gain(actor, critic, va_w)
    log(f"stage 4: val K1 {val['K1']:.4f} K2 {val['K2']:.4f} K2-K1 {val['K2-K1']}")
    w_tr = critic_stage.preferences(a.train, a.seed + 30)
    data = None
    for p in range(a.passes):
        actor.eval()
        new = collect(actor, critic, tr_w, w_tr, a.rounds, 7_000_000 + 100_000 * p)
        data = new if data is None else {k: np.concatenate([data[k], new[k]]) for k in new}
        if p == 0:            # round 0 is held to the stage-4 actor in every pass
            cand0 = {k: new[k] for k in ("noise0", "cand0")}
        else:                 # same worlds in the same order: the rows line up with pass 1's
            for k in cand0:
                data[k][-len(new["world"]):] = cand0[k]
        log(f"pass {p + 1}: {len(new['world'])} rows, mean target gain {new['gain'].mean():.4f}")
        train_generator(actor, data, tr_w, va_w, critic, a, log, rows, f"generator{p + 1}")
    if a.critic_epochs:
        actor.eval()
        for p in critic.parameters():
            p.requires_grad_(True)
        w_c, w_v = critic_stage.preferences(a.train, a.seed + 40), critic_stage.preferences(a.val, a.seed + 50)
        d = critic_stage.collect(actor, critic, cfg, tr_w, w_c, 5_000_000)
        v = critic_stage.collect(actor, critic, cfg, va_w, w_v, 6_000_000)
        log(f"critic step data: mean true PDMS of the loop's candidates {d['labels'][..., 5].mean():.3f}")
        crows = []
        critic_stage.fit(critic, d, actor, a.critic_epochs, a.critic_lr, a.seed + 2, log, "critic", v, crows)
        critic.eval()
        val = k_gain(actor, critic, va_w)
        log(f"after the critic step: val K1 {val['K1']:.4f} K2 {val['K2']:.4f} K2-K1 {val['K2-K1']}")
        rows.append({"stage": "critic", "epoch": a.critic_epochs, "val_K1": val["K1"], "val_K2": val["K2"],
                     "val_K2-K1": val["K2-K1"][0], **{k: v for k, v in crows[-1].items() if k.startswith("auc_")}})
    export.save(actor, critic, cfg, a.out)
    log(f"saved {a.out} ({export.model_version(a.out)})")
    a.log_dir.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(a.log_dir / "demo_generator_log.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(rows)


if __name__ == "__main__":
    main()
