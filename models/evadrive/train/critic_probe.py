"""Issue 34's first check: which of the two information bottlenecks limits the critic?

The served demo actor is frozen; its loop (K = 4, the served steps) proposes the candidates of
every round on train and validation worlds; the scorer labels each. Four critics are then
compared on the validation candidates (the network's rows), per round and objective, by ROC AUC
against pass (sub-score 1):
- `served`: the shipped critic's (spliced) rewards, as the server returns them;
- `gather-coarse`: a trajectory critic that reads the scene at each candidate pose (a bilinear
  gather at points of the ego's footprint and ahead of it) from today's tokens, read as the
  raster they are cut from (8 channels, 4 m cells, vehicles at t = 0, 1, 2 s only);
- `gather-fine`: the same critic on a richer raster a BEV backbone with an occupancy head could
  give: 1 m cells, the drivable area and route, and the other vehicles at each plan time step;
- `gather-fine+pooled`: the same, with the pooled A_hat branch too (README §5b's form).
The gather critics differ only in the features, so (served vs gather-coarse) measures the
critic form and (gather-coarse vs gather-fine) the features. `pick` is the true PDMS of each
critic's best `wbar . r` among rounds 1-2's candidates, beside the oracle's.

    .venv/bin/python -m evadrive.critic_probe --train 1500 --val 400 --epochs 12
"""
from __future__ import annotations

import argparse
import json
import math
import pickle
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from evadrive.contract import export
from evadrive.world import features
from evadrive.world import labelled
from evadrive.world import scorer
from evadrive.evaluate.scores import _auc
from evadrive.contract.planner import Request, plan
from evadrive.world.world import TIME_GRID, project

ROOT = Path(__file__).resolve().parents[3]
SUB = scorer.SUBSCORES
PRESETS = np.array([[0.3, 0.25, 0.1, 0.2, 0.15], [0.2, 0.2, 0.2, 0.2, 0.2], [0.15, 0.15, 0.4, 0.15, 0.15],
                    [0.2, 0.2, 0.1, 0.2, 0.3]], np.float32)

# --- the fine raster ------------------------------------------------------------------------
FINE_RES = 1.0
FINE_EXTENT = ((-8.0, 56.0), (-16.0, 16.0))
FINE_T = tuple(0.5 * (p + 1) for p in range(8))      # the plan's pose times


def _grid(res, extent):
    xs = np.arange(extent[0][0], extent[0][1], res) + res / 2
    ys = np.arange(extent[1][0], extent[1][1], res) + res / 2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1)


_FINE = _grid(FINE_RES, FINE_EXTENT)


def fine_raster(sc) -> np.ndarray:
    """[C = 12, 64, 32]: drivable, route, vehicles at t = 0.5..4 s (8), static, lane centres."""
    g = _FINE
    on_road, route, centres, _ = features._map_layers(sc, g)
    movers = ~sc.agent_static
    layers = [on_road, route]
    for t in FINE_T:
        i = int(round(t / (TIME_GRID[1] - TIME_GRID[0])))
        layers.append(features._in_boxes(g, sc.agents[movers, i], sc.agent_size[movers]))
    layers.append(features._in_boxes(g, sc.agents[sc.agent_static, 0], sc.agent_size[sc.agent_static]))
    layers.append(centres)
    return np.stack(layers).astype(np.float32)


def coarse_raster(tokens: np.ndarray) -> np.ndarray:
    """Today's [32, 32] tokens back to the [8, 16, 8] raster of 4 m cells they were pooled to."""
    px, py = features.PATCHES
    cx, cy = features.CELLS
    C = len(features.CHANNELS)
    r = tokens.reshape(px, py, C, cx, cy).transpose(2, 0, 3, 1, 4)      # [C, px, cx, py, cy]
    return r.reshape(C, px * cx, py * cy).astype(np.float32)


# --- data -----------------------------------------------------------------------------------

def _scene(args):
    split, i = args
    sc = labelled.generate(split, i)
    f = features.encode(sc)
    return sc, f, fine_raster(sc)


def collect(model: Path, split: str, n: int, seed0: int, cache: Path):
    path = cache / f"probe2_{split}_{n}_{seed0}.pkl"
    if path.is_file():
        from evadrive.world import cache as cache_file
        return cache_file.load(path)
    from multiprocessing import Pool
    with Pool(2) as pool:
        worlds = pool.map(_scene, [(split, i) for i in range(n)], chunksize=8)
    actor, critic, cfg = export.load(model)
    g = np.random.default_rng(seed0)
    w = g.dirichlet(np.ones(5), n).astype(np.float32)
    use = g.random(n) < 0.5
    w[use] = PRESETS[g.integers(0, 4, use.sum())]
    out = {k: [] for k in ("traj", "served", "labels", "wbar", "ego", "hist", "tokens", "fine", "v")}
    for lo in range(0, n, 64):
        chunk = range(lo, min(n, lo + 64))
        reqs = [Request(worlds[i][1]["ego_status"], worlds[i][1]["history"], worlds[i][1]["image_features"],
                        w[i], 4, cfg.default_guidance, seed0 + i) for i in chunk]
        results = plan(actor, critic, reqs, dtype=torch.float32)
        # the network's own rows (before the splice): what the critic is asked to rate
        st = lambda k: torch.from_numpy(np.stack([getattr(q, k) for q in reqs]).astype(np.float32))  # noqa: E731
        with torch.no_grad():
            cache_ = actor.encode_scene(st("ego_status"), st("history"), st("image_features"),
                                        torch.from_numpy(np.stack([cfg.preference_bar(q.preference) for q in reqs])).float())
            refined, pooled, raw = [], [], []
            for t in range(4):
                an = torch.from_numpy(np.stack([r.rounds[t].anchors for r in results]).astype(np.float32))
                ep = torch.from_numpy(np.stack([r.rounds[t].noise for r in results]).astype(np.float32))
                _, tr_, a_hat = actor.propose(cache_, an, ep, t)
                refined.append(tr_.numpy()), pooled.append(a_hat.amax(-2).numpy())
                raw.append(critic(a_hat, cache_.wbar).numpy())
        refined, pooled, raw = (np.stack(x, 1) for x in (refined, pooled, raw))   # [B, K, N, ...]
        for j, (i, res) in enumerate(zip(chunk, results)):
            sc, f, fine = worlds[i]
            traj = refined[j]                                                # [K, N, P, 3]
            s = scorer.score(sc, traj.reshape(-1, 8, 3))
            out["traj"].append(traj.astype(np.float32))
            out["v"].append(pooled[j].astype(np.float32))
            out["served"].append(raw[j].astype(np.float32))
            out["labels"].append(np.stack([s[k] for k in SUB + ("PDMS",)], -1).reshape(traj.shape[0], -1, 6))
            out["wbar"].append(w[i] / w[i].sum())
            out["ego"].append(f["ego_status"])
            out["hist"].append(f["history"])
            out["tokens"].append(f["image_features"])
            out["fine"].append(fine)
    data = {k: np.stack(v) for k, v in out.items()}
    cache.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(data))
    return data


# --- the gather critic ------------------------------------------------------------------------

# Sample points in the pose's own frame (along heading u, left v), metres: the ego box's
# centre, corners and edge midpoints, and points ahead where TTC's projection reaches.
POINTS = np.array([(u, v) for u in (-2.45, 0.0, 2.45) for v in (-1.0, 0.0, 1.0)]
                  + [(u, 0.0) for u in (5.0, 8.0, 12.0, 16.0)], np.float32)


def gather(raster, traj, res, x0, y0):
    """Bilinear samples of raster [B, C, H, W] at POINTS around each pose of traj [B, N, P, 3]
    -> [B, N, P, Q, C]; outside the raster reads 0."""
    B, C, H, W = raster.shape
    pts = torch.as_tensor(POINTS)
    c, s = torch.cos(traj[..., 2:3]), torch.sin(traj[..., 2:3])
    px = traj[..., None, 0] + c * pts[:, 0] - s * pts[:, 1]          # [B, N, P, Q]
    py = traj[..., None, 1] + s * pts[:, 0] + c * pts[:, 1]
    gx = (px - x0) / res - 0.5                                        # cell-centre coordinates
    gy = (py - y0) / res - 0.5
    # grid_sample wants (x = column = W axis, y = row = H axis) in [-1, 1], align_corners=False
    grid = torch.stack([(gy + 0.5) / W * 2 - 1, (gx + 0.5) / H * 2 - 1], -1)
    shp = grid.shape
    out = nn.functional.grid_sample(raster, grid.reshape(B, -1, 1, 2), mode="bilinear",
                                    padding_mode="zeros", align_corners=False)   # [B, C, NPQ, 1]
    return out[..., 0].permute(0, 2, 1).reshape(*shp[:-1], C)


class GatherCritic(nn.Module):
    def __init__(self, C: int, P: int = 8, d: int = 64):
        super().__init__()
        Q = len(POINTS)
        self.gather_w = nn.Parameter(torch.randn(P, Q * C, d) / math.sqrt(Q * C))
        self.pose_embed = nn.Linear(3, d)
        self.time_embed = nn.Parameter(torch.zeros(P, d))
        self.pose_mlp = nn.Linear(d, d)
        self.traj_embed = nn.Linear(P * 3 + 4 * 3 + 8, d)
        self.pref_embed = nn.Linear(5, d)
        self.head = nn.Sequential(nn.Linear(3 * d, d), nn.ReLU(), nn.Linear(d, 5))
        self.pool = nn.Linear(64, d)

    def forward(self, g, traj_n, hist_n, ego, wbar, v_pool):
        """g [B, N, P, Q, C], traj_n [B, N, P, 3] normalised, hist_n [B, 4, 3], ego [B, 8], wbar [B, 5]."""
        B, N, P = g.shape[:3]
        e = torch.einsum("bnpk,pkd->bnpd", g.reshape(B, N, P, -1), self.gather_w)
        e = torch.relu(e + self.pose_embed(traj_n) + self.time_embed)
        v = torch.relu(self.pose_mlp(e)).amax(2)                       # [B, N, d]
        flat = torch.cat([traj_n.reshape(B, N, -1), hist_n.reshape(B, 1, -1).expand(B, N, -1),
                          ego[:, None].expand(B, N, 8) / 10], -1)
        u = torch.relu(self.traj_embed(flat) + self.pref_embed(wbar)[:, None])
        a = torch.relu(self.pool(v_pool)) * self.use_pool
        return torch.sigmoid(self.head(torch.cat([v, u, a], -1)))


OFF = torch.tensor([1.2, 20.0, 2.0])
SCALE = torch.tensor([56.9, 46.0, 3.9])


def _norm(x):
    return 2 * (x + OFF) / SCALE - 1


def _batch(data, idx, kind):
    t = lambda k: torch.from_numpy(data[k][idx])  # noqa: E731
    traj = t("traj").flatten(1, 2)                                   # [B, K N, P, 3]
    if kind == "fine":
        g = gather(t("fine"), traj, FINE_RES, FINE_EXTENT[0][0], FINE_EXTENT[1][0])
    else:
        raster = torch.from_numpy(np.stack([coarse_raster(x) for x in data["tokens"][idx]]))
        g = gather(raster, traj, 4.0, features.EXTENT[0][0], features.EXTENT[1][0])
    return g, _norm(traj), _norm(t("hist")), t("ego"), t("wbar"), t("v").flatten(1, 2), t("labels").flatten(1, 2).float()


def train_critic(tr, kind, epochs, seed, log, use_pool=False):
    torch.manual_seed(seed)
    C = tr["fine"].shape[1] if kind == "fine" else len(features.CHANNELS)
    net = GatherCritic(C)
    net.use_pool = float(use_pool)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    n = len(tr["traj"])
    steps = epochs * (n // 32)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps)
    g = np.random.default_rng(seed)
    # rare safety failures weigh more (train.losses.safety_weights' idea)
    for ep in range(epochs):
        perm = g.permutation(n)
        tot = 0.0
        for b in range(n // 32):
            x = _batch(tr, perm[b * 32:(b + 1) * 32], kind)
            y = x[-1][..., :5]
            r = net(*x[:-1])
            wgt = 1 + 3 * (y[..., [0, 3]] < 0.5).float()
            bce = nn.functional.binary_cross_entropy(r, y, reduction="none")
            bce = (bce[..., [1, 2, 4]].mean() * 3 + (bce[..., [0, 3]] * wgt).mean() * 2) / 5
            wb = x[4][:, None]
            rank = -(torch.softmax((y * wb).sum(-1) / 0.05, -1)
                     * torch.log_softmax((r * wb).sum(-1) / 0.05, -1)).sum(-1).mean()
            loss = bce + 0.1 * rank
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach())
        log(f"{kind} epoch {ep + 1}/{epochs} loss {tot / (n // 32):.4f}")
    return net


@torch.no_grad()
def predict(net, data, kind):
    out = []
    for lo in range(0, len(data["traj"]), 64):
        idx = np.arange(lo, min(len(data["traj"]), lo + 64))
        x = _batch(data, idx, kind)
        out.append(net(*x[:-1]).numpy().reshape(len(idx), *data["traj"].shape[1:3], 5))
    return np.concatenate(out)


def auc_table(pred, labels):
    """{round: {objective: AUC}}: pass (sub-score 1, as evaluate.py) vs fail."""
    K = labels.shape[1]
    tab = {}
    for t in range(K):
        row = {}
        for o, name in enumerate(SUB):
            y = labels[:, t, :, o]
            y = y >= 1.0 - 1e-9                  # pass, as evadrive/evaluate/run.py's AUC table
            row[name] = _auc([(pred[s, t, :, o], y[s]) for s in range(len(y))])
        tab[t + 1] = row
    return tab


def pick_quality(pred, data, t_last=1):
    """Mean true PDMS of the candidate each critic ranks first by wbar . r among all candidates
    of rounds 0..t_last (the oracle: the true best), a loop-free reading of the pick."""
    r = pred[:, :t_last + 1].reshape(len(pred), -1, 5)
    lab = data["labels"][:, :t_last + 1].reshape(len(pred), -1, 6)
    s = (r * data["wbar"][:, None]).sum(-1)
    i = s.argmax(1)
    return float(lab[np.arange(len(lab)), i, 5].mean()), float(lab[..., 5].max(1).mean())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", type=Path, default=ROOT / "models" / "demo")
    ap.add_argument("--train", type=int, default=1500)
    ap.add_argument("--val", type=int, default=400)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", type=Path, default=ROOT / "models" / ".cache")
    ap.add_argument("--out", type=Path, default=ROOT / "models" / "eval" / "critic_probe.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    log = lambda m: print(f"[{time.time() - t0:7.1f}s] {m}", flush=True)  # noqa: E731
    tr = collect(args.model, "train", args.train, 10_000, args.cache)
    log(f"train candidates {tr['traj'].shape}")
    va = collect(args.model, "val", args.val, 20_000, args.cache)
    log(f"val candidates {va['traj'].shape}")
    res = {"served": {"auc": auc_table(va["served"], va["labels"]), "pick": pick_quality(va["served"], va)}}
    for kind, pool in (("coarse", False), ("fine", False), ("fine", True)):
        net = train_critic(tr, kind, args.epochs, 0, log, pool)
        p = predict(net, va, kind)
        name = f"gather-{kind}" + ("+pooled" if pool else "")
        res[name] = {"auc": auc_table(p, va["labels"]), "pick": pick_quality(p, va)}
        log(name + " " + json.dumps(res[name]))
    res["served"]["auc"] = res["served"]["auc"]
    log(json.dumps(res["served"]))
    args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, **res}, indent=1))


if __name__ == "__main__":
    main()
