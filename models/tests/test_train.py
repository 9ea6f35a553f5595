"""APO training end to end at toy size: the loop in the graph (elitist, K drawn per batch), the
critic's listwise term, the export, and a fine-tune from the exported folder (--init)."""
import csv

import torch  # noqa: F401  (a required dependency: missing it must fail, not skip)

from evadrive.contract import export
from evadrive.train import apo as train
from evadrive.train import data, losses


def test_train_then_finetune(tmp_path):
    common = ["--config", "demo-coarse", "--train", "24", "--val", "6", "--steps", "2", "--batch", "6",
              "--cycle", "1", "--threads", "1", "--workers", "1", "--cache", str(tmp_path / "cache")]
    out, logs = tmp_path / "m", tmp_path / "logs"
    train.main(common + ["--epochs", "3", "--stop-after", "2", "--out", str(out), "--log-dir", str(logs)])
    rows = list(csv.DictReader(open(logs / "demo_log.csv")))
    assert [r["phase"] for r in rows] == ["actor", "critic"]          # stopped after 2 of 3
    assert float(rows[1]["rank"]) > 0 and float(rows[1]["bce"]) > 0
    actor, critic, cfg = export.load(out)
    assert cfg.loop == "elitist" and cfg.n_elite == 4
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    out2 = tmp_path / "m2"
    train.main(common + ["--epochs", "1", "--init", str(out), "--out", str(out2), "--log-dir", str(tmp_path / "l2"),
                         "--refine-step", "0.5", "--refine-weight", "1.0"])
    tuned, _, _ = export.load(out2)
    assert torch.equal(tuned.anchors, before["anchors"])             # the vocabulary is kept
    assert any(not torch.equal(v, before[k]) for k, v in tuned.state_dict().items())
    out3 = tmp_path / "m3"                                           # a last critic cycle only
    train.main(common + ["--epochs", "1", "--init", str(out), "--critic-only", "--min-rounds", "2",
                         "--out", str(out3), "--log-dir", str(tmp_path / "l3")])
    actor3, critic3, _ = export.load(out3)
    assert all(torch.equal(v, before[k]) for k, v in actor3.state_dict().items())
    _, critic1, _ = export.load(out)
    assert any(not torch.equal(v, critic1.state_dict()[k]) for k, v in critic3.state_dict().items())


def test_safety_weight_weighs_up_only_nc_and_ttc_failures():
    # columns NC, DAC, EP, TTC, C; one candidate fails NC and DAC, one TTC and C, one nothing
    target = torch.tensor([[[0.0, 0.0, 0.7, 1.0, 1.0], [1.0, 1.0, 0.2, 0.0, 0.0], [1.0] * 5]])
    w = losses.safety_weights(target, 4.0)
    assert w.tolist() == [[[4, 1, 1, 1, 1], [1, 1, 1, 4, 1], [1] * 5]]
    assert losses.safety_weights(target, 1.0).eq(1).all()


def test_near_speed_term_sees_a_slow_first_second_that_the_pose_l1_barely_sees():
    def plan(*speeds):          # straight ahead, each half second at its speed (m/s)
        x = torch.cumsum(0.5 * torch.tensor(speeds, dtype=torch.float64), 0)
        return torch.stack([x, torch.zeros(8), torch.zeros(8)], -1)
    expert = plan(*[20.0] * 8)
    dip = plan(20.0, 19.5, 20.5, *[20.0] * 5)      # 0.5 m/s slow at 0.5-1 s, made up after
    assert losses.near_speed_l1(expert, expert).item() == 0.0
    assert abs(losses.near_speed_l1(dip, expert).item() - 0.25) < 1e-9       # (0 + 0.5) / 2 m/s
    assert abs(losses.traj_l1(dip, expert).item() - 0.25 / 8) < 1e-9          # 0.25 m at one pose of 8


def test_dagger_cache_is_named_by_the_driving_models_weights(tmp_path):
    """The chain's stage folders carry the pid: the DAgger scenes a model drove are found again
    under another folder name with the same weights, and not for other weights."""
    import shutil
    from conftest import MODELS
    a, b, c = tmp_path / "highway-v4-111", tmp_path / "highway-v4-222", tmp_path / "highway-v4-111x"
    for d in (a, b, c):
        shutil.copytree(MODELS / "tiny", d)
    crit = c / export.CRITIC_FILE
    crit.write_bytes(crit.read_bytes()[:-1] + bytes([crit.read_bytes()[-1] ^ 1]))
    key = [data.cache_path("dagger", 1500, tmp_path, "highway", d) for d in (a, b, c)]
    assert key[0] == key[1] and key[0] != key[2]
    assert export.content_version(a) in key[0].name
    assert data.cache_path("train", 6000, tmp_path, "highway") != key[0]    # IDM/MOBIL-driven scenes


def test_train_critic_keeps_the_actor_and_trains_the_gather_critic(tmp_path):
    """Stage 4 at toy size (README §17): the coarse actor widened with zero columns, the
    critic trained on both passes' loop candidates, a format-4 model that loads."""
    import numpy as np
    from conftest import MODELS
    from evadrive.train import critic as train_critic
    out, logs = tmp_path / "m", tmp_path / "logs"
    train_critic.main(["--init", str(MODELS / "previous" / "demo-v4"), "--out", str(out), "--train", "8", "--val", "4",
                       "--epochs", "1", "--epochs2", "1", "--cache", str(tmp_path / "cache"),
                       "--log-dir", str(logs)])
    actor, critic, cfg = export.load(out)
    coarse, pooled, _ = export.load(MODELS / "previous" / "demo-v4")
    assert cfg.gather and cfg.format_version == 4 and cfg.d_image == 800
    for k, v in coarse.state_dict().items():
        w = actor.state_dict()[k]
        if k == "image_proj.weight":
            assert torch.equal(w[:, :32], v) and not w[:, 32:].any()
        else:
            assert torch.equal(w, v), k
    assert not torch.equal(critic.state_dict()["mlp.0.weight"], pooled.state_dict()["mlp.0.weight"])
    rows = list(csv.DictReader(open(logs / "demo_critic_log.csv")))
    assert [r["pass"] for r in rows] == ["pass1", "pass2"]
    for r in rows:              # an AUC, or NaN where a toy validation set has one class only
        auc = float(r["auc_r1_NC"])
        assert np.isnan(auc) or 0.0 <= auc <= 1.0, auc
    assert (logs / "demo_critic_curve.png").is_file()


def test_refine_targets_are_the_plan_or_better_by_the_true_scorer():
    """Stage 5's local search (README §17): the first variant is the plan itself, a target is
    kept only where it beats its plan by min_gain in the preference's utility, and a standing
    plan has nothing to re-time."""
    import numpy as np
    from evadrive.evaluate.run import held_out
    from evadrive.train import refine_targets as rt
    from evadrive.world import scorer
    sc = held_out(4, "test")[0][0]
    plans = np.stack([sc.expert, sc.expert * np.array([0.6, 0.6, 1.0]), np.zeros_like(sc.expert)])
    v = rt.variants(plans[1], sc.history)
    assert np.array_equal(v[0], plans[1]) and len(v) > 10
    assert rt.variants(plans[2], sc.history).shape == (1, 8, 3)
    wbar = np.full(5, 0.2)
    target, gain = rt.targets(sc, plans, wbar)
    u_plan, u_target = (rt.utility(scorer.score(sc, x), wbar) for x in (plans, target))
    for m in range(len(plans)):
        if gain[m] > 0:
            assert u_target[m] >= u_plan[m] + 0.01 and np.isclose(u_target[m] - u_plan[m], gain[m])
        else:
            assert np.array_equal(target[m], plans[m])


def test_train_generator_holds_round_0_and_trains_the_refinements(tmp_path):
    """Stage 5 at toy size: the actor changes, the log has a row per generator epoch and the
    critic step's, and the result is a format-4 model that loads."""
    from conftest import MODELS
    from evadrive.train import generator
    out, logs = tmp_path / "m", tmp_path / "logs"
    generator.main(["--init", str(MODELS / "previous" / "demo-v5"), "--out", str(out), "--train", "8", "--val", "4",
                    "--passes", "2", "--gen-epochs", "1", "--batch", "4", "--critic-epochs", "1",
                    "--cache", str(tmp_path / "cache"), "--log-dir", str(logs)])
    actor, critic, cfg = export.load(out)
    before, _, _ = export.load(MODELS / "previous" / "demo-v5")
    assert cfg.gather and cfg.format_version == 4
    assert not torch.equal(actor.state_dict()["stage2.head.0.weight"], before.state_dict()["stage2.head.0.weight"])
    rows = list(csv.DictReader(open(logs / "demo_generator_log.csv")))
    assert [r["stage"] for r in rows] == ["generator1", "generator2", "critic"]
