"""APO's losses (train.apo): the multi-round loop of README §6 in the graph (rollout), the
actor's imitation, diversity, adversarial and KL terms (actor_loss) and the critic's BCE,
listwise and alignment terms (critic_loss), with their distances."""
from __future__ import annotations

import numpy as np

from evadrive.contract import pareto
from evadrive.world import expert
from evadrive.world import scorer
from evadrive.world.world import DT

SUB = scorer.SUBSCORES
W = {"traj": 1.0, "heading": 5.0, "y1": 0.5, "cls": 0.1, "div": 0.05, "adv": 0.1, "kl": 0.05,
     "adv_critic": 0.05, "rank": 0.1}
LIST_T = 0.05          # ListNet temperature on wbar . r (rewards in [0, 1])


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
    (0, 0, 0) -> [...]. The closed loop's tracker (episode.Tracker) follows a plan's speed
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
