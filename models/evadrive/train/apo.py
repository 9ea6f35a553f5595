"""APO training of the actor and critic on the synthetic world (paper appendix; README §16, §17).

    python -m evadrive.train --config demo --out models/demo

Data: `--train` / `--val` scenes of evadrive/world/world.py with their expert proposals (scores, progress and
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
import time
from pathlib import Path

import numpy as np

from evadrive.world.expert import constant_velocity
from evadrive.world import expert
from evadrive.world import features
from evadrive.world import scorer
from evadrive.contract.config import CONFIGS, PRESETS
from evadrive.train import data, losses

ROOT = Path(__file__).resolve().parents[2]
SUB = losses.SUB
W = losses.W


# --- evaluation through the contract's planner ---------------------------------------------

def evaluate(actor, critic, scenes, arrays, K: int = 2, M: int = 4, preset: str = "balanced") -> dict:
    """The README §6 planner (float32, seed = scene index) on scenes; mean sub-scores of its answers."""
    import torch

    from evadrive.contract.planner import Request, plan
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
    ap.add_argument("--out", type=Path, default=ROOT / "previous" / "demo-v4")
    ap.add_argument("--log-dir", type=Path, default=ROOT / "train")
    ap.add_argument("--cache", type=Path, default=ROOT / ".cache")
    ap.add_argument("--data", choices=("world", "highway"), default="world",
                    help="training scenes: the synthetic world, or highway-env episodes (evadrive/highway/data.py)")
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

    from evadrive.contract import export
    from evadrive.contract.actor import Actor
    from evadrive.contract.critic import Critic
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    served = CONFIGS[args.config]
    # Training and its validation run format 2's loop (losses.rollout() has no steps); the served steps
    # of README §6 step 2 were chosen on validation worlds after training and are only written
    # to the exported manifest, so the seeded command still makes the committed weights.
    cfg = dataclasses.replace(served, elite_step=0.0, offspring_step=1.0)
    assert (cfg.n_image_tokens, cfg.d_image) == (features.N_TOKENS, features.D_FEATURE)

    t0 = time.time()
    train_scenes, tr = data.dataset("train", args.train, args.workers, args.cache, args.data)
    val_scenes, va = data.dataset("val", args.val, args.workers, args.cache, args.data)
    if args.dagger is not None:          # DAgger: add the states the model visits when it drives
        d_scenes, da = data.dataset("dagger", args.dagger_scenes, args.workers, args.cache, "highway", args.dagger)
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
                actor.anchors.copy_(torch.from_numpy(data.kmeans_anchors(tr["expert"], cfg.n_candidates, args.seed)))
    else:
        actor, critic = Actor(cfg), Critic(cfg)
        vocab_np = data.kmeans_anchors(tr["expert"], cfg.n_candidates, args.seed)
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
                loss, terms = losses.actor_loss(actor, critic, ref, cache, batch, vocab, args, gen, full)
                opt_a.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
                opt_a.step(), sched["actor"].step()
            else:
                with torch.no_grad():
                    cache = actor.encode_scene(batch["ego"], batch["hist"], batch["img"], torch.from_numpy(wbar))
                loss, terms = losses.critic_loss(actor, critic, [train_scenes[i] for i in idx], cache, batch, vocab, args, gen)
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
