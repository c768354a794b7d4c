"""Component metrics (F1, per-track spread, trial instants); `dsafe ablate` and `dsafe eval` on a tiny store."""

import json
import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest
import torch

from dsafe_agents.evaluation.component_metrics import (
    _unsafe_ahead,
    f1_scores,
    forecast_safety,
    mean_std,
    trial_instants,
)
from dsafe_agents.evaluator import min_ade_k, min_aoe_k


def test_f1_hand_computed():
    pred = [True, True, False, False, True, False]
    truth = [True, False, True, False, True, False]
    s = f1_scores(pred, truth)
    assert (s["tp"], s["fp"], s["fn"], s["tn"]) == (2, 1, 1, 2)
    assert s["precision"] == pytest.approx(2 / 3) and s["recall"] == pytest.approx(2 / 3)
    assert s["f1"] == pytest.approx(2 / 3)
    s = f1_scores([True, True, True], [True, False, False])
    assert s["f1"] == pytest.approx(2 * 1 / (2 * 1 + 2))
    none = f1_scores([False, False], [False, False])  # nothing to detect, nothing flagged: undefined, not 1
    assert math.isnan(none["f1"]) and math.isnan(none["precision"]) and none["tn"] == 2
    with pytest.raises(ValueError, match="same length"):
        f1_scores([True], [True, False])


def test_mean_std_and_metric_picks():
    assert mean_std([1.0, 3.0, float("nan")]) == (2.0, 1.0)
    assert all(math.isnan(v) for v in mean_std([]))
    # minADE over K samples is the best sample's mean error; minAOE wraps the angle difference
    true = torch.zeros(1, 2, 2)
    pred = torch.stack([torch.full((2, 2), 3.0), torch.tensor([[0.0, 1.0], [0.0, 3.0]])])[None]  # (1, 2, 2, 2)
    assert float(min_ade_k(pred, true)) == pytest.approx(2.0)  # second sample: (1 + 3) / 2
    th = torch.tensor([[[math.pi - 0.1, -math.pi + 0.1], [1.0, 1.0]]])
    assert float(min_aoe_k(th, torch.tensor([[math.pi, math.pi]]))) == pytest.approx(0.1, abs=1e-6)


def test_trial_instants_and_unsafe_ahead():
    sdf = np.ones(30)
    sdf[20] = -0.5
    ahead = _unsafe_ahead(sdf, np.zeros(30, bool), 3)
    assert np.flatnonzero(ahead).tolist() == [17, 18, 19]
    ts = trial_instants(ahead, 2, 26, 4, 0.5)
    assert len(ts) == 4 and np.isin([17, 19], ts).all() and ts.min() >= 2 and ts.max() <= 26
    assert trial_instants(ahead, 2, 26, 4, 0.0).tolist() == [2, 10, 18, 26]
    assert len(trial_instants(ahead, 5, 4, 3, 0.5)) == 0
    with pytest.raises(ValueError, match="risky_fraction"):
        trial_instants(ahead, 0, 5, 2, 1.5)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    from conftest import centerline_store

    return centerline_store(tmp_path_factory.mktemp("store") / "tiny.zarr", episodes=3, max_steps=60)


class _Root(dict):
    attrs = {"env_id": "DSafeCarRacing-v0", "env_kwargs": {}, "drivers": [{"name": "a"}, {"name": "b"}]}


def test_forecast_safety_counts_false_alarms_on_safe_windows_and_catches_unsafe_ones():
    import gymnasium as gym

    import dsafe_env  # noqa: F401  (registers the envs)

    env = gym.make("DSafeCarRacing-v0")
    env.reset(seed=3)
    road = torch.as_tensor(env.unwrapped.track_centerline[:15], dtype=torch.float32)  # (T, 2) on the road
    env.close()
    away = road + 1000.0  # far off the map: V <= 0
    # window 0: the recorded future stays on the road, 2 of 3 forecasts leave it (alarmed, a false alarm);
    # window 1: the future stays, 1 of 3 leaves (not alarmed); window 2: the future leaves, all forecasts too
    plans = torch.stack([torch.stack([away, away, road]), torch.stack([road, away, road]),
                         torch.stack([away, away, away])])
    future = torch.stack([road, road, away])
    held = torch.stack([away, road, road])
    root = _Root({"meta/episode_seeds": np.array([3, 3]), "meta/episode_driver": np.array([0, 1])})
    m = forecast_safety(root, np.array([0, 1, 1]), plans, future, {"hold_last_action": held}, horizon=15)
    assert (m["safe_windows"], m["unsafe_windows"]) == (2, 1)
    assert m["false_alarms"] == 0.5 and m["alarm_recall"] == 1.0
    assert m["forecast_exits_safe"] == pytest.approx(0.5)  # (2/3 + 1/3) / 2
    assert m["hold_last_action_false_alarms"] == 0.5 and m["hold_last_action_alarm_recall"] == 0.0
    a = m["by_driver"]["a"]
    assert a["safe_windows"] == 1 and a["false_alarms"] == 1.0 and math.isnan(a["alarm_recall"])
    assert m["by_driver"]["b"] == {"safe_windows": 1, "false_alarms": 0.0, "alarm_recall": 1.0}


def test_ablate_and_eval_end_to_end(tiny_store, tmp_path, capsys, usage_error):
    from dsafe_agents.cli import main

    out = tmp_path / "abl"
    argv = ["ablate", "--out", str(out), "--eval-data", str(tiny_store), "--copilot-data", str(tiny_store),
            "--train-steps", "2", "--batch-size", "8", "--encoder-steps", "2", "--encoder-images", "40",
            "--eval-windows", "4", "--tracks", "2", "--trials", "2", "--tables", "4", "5", "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert '"budget_name": "quick"' in text and '"steps": 2' in text  # prints the config it ran with
    md = (out / "tables.md").read_text()
    for row in ("| Ours |", "| LSTM-GMM |", "| BET |", "| Ours (guided) |", "| Ours (unguided) |"):
        assert row in md
    assert "Table IV" in md and "Table V" in md and "Table I:" in md  # Table IV needs the default evaluator
    breakdown = md[md.index("Copilot trials by instant"):]
    assert "| bet_default |" in breakdown and breakdown.count("/") >= 2 * 4  # (unsafe/trials) at both instants
    rec = json.loads((out / "records" / "copilot_bet_default.json").read_text())
    assert rec["backbone"] == "bet" and rec["tracks"] == 2 and rec["trials"] == 4
    assert rec["tp"] + rec["fp"] + rec["fn"] + rec["tn"] == 4 and rec["replay_error_max"] < 1e-6
    ev = json.loads((out / "records" / "evaluator_lstm_gmm_default.json").read_text())
    assert ev["config"]["t_obs"] == 20 and ev["config"]["num_modes"] == 5 and ev["minADE_K"] > 0
    assert ev["tracks"] == len(ev["minADE_K_per_track"]) >= 1 and ev["recorded_actions_ADE"] >= 0
    assert ev["minADE_K"] == pytest.approx(np.mean(ev["minADE_K_per_track"]))
    meta = json.loads((out / "ablate.json").read_text())
    assert meta["config"]["budget"]["trials"] == 2 and meta["stage_wall_s_total"] > 0
    # on two worker processes: the same checkpoints' records
    pool = tmp_path / "abl_pool"
    assert main([*argv[:2], str(pool), *argv[3:argv.index("--tables") + 1], "4", "--no-progress",
                 "--workers", "2"]) == 0
    for name in ("diffusion", "lstm_gmm", "bet"):
        a, b = (json.loads((o / "records" / f"evaluator_{name}_default.json").read_text()) for o in (out, pool))
        assert a["minADE_K_per_track"] == b["minADE_K_per_track"] and a["minAOE_K"] == b["minAOE_K"], name
    assert not (pool / "records" / "copilot_bet_default.json").exists()
    # a second run reuses every finished stage
    assert main(argv) == 0
    assert json.loads((out / "ablate.json").read_text())["wall_s_this_invocation"] < meta["wall_s_this_invocation"]
    capsys.readouterr()
    # the baselines are drop-in checkpoints for `dsafe eval`, F1 trials included
    ck = out / "copilot" / "lstm_gmm_default" / "copilot.pt"
    assert main(["eval", "copilot", "--checkpoint", str(ck), "--data", str(tiny_store), "--windows", "4",
                 "--samples", "2", "--latent-cache", str(out / "latent_cache"), "--f1-tracks", "1",
                 "--f1-trials", "2", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "collision rate" in text and "F1 of unsafe-plan detection on 1 tracks x 2 trials" in text
    ck = out / "evaluator" / "bet_default" / "evaluator.pt"
    assert main(["eval", "evaluator", "--checkpoint", str(ck), "--data", str(tiny_store), "--windows", "4",
                 "--latent-cache", str(out / "latent_cache"), "--no-progress"]) == 0
    assert "minADE-15" in capsys.readouterr().out
    for argv_eval, message in (
        (["eval", "copilot", "--checkpoint", str(ck), "--data", str(tiny_store), "--no-progress"],
         "expected a 'copilot'"),
        (["eval", "copilot", "--checkpoint", str(out / "copilot" / "bet_default" / "copilot.pt"), "--data",
          str(tiny_store), "--windows", "2", "--samples", "1", "--f1-tracks", "1", "--guided", "--latent-cache",
          str(out / "latent_cache"), "--no-progress"], "safety guidance needs a diffusion copilot")):
        with pytest.raises(SystemExit) as e:  # a usage error: status 2, the command's prefix and the reason
            main(argv_eval)
        assert e.value.code == 2 and "dsafe eval: error: " in (err := capsys.readouterr().err) and message in err
    bad = str(tmp_path / "bad")
    assert "budget steps must be an integer >= 1, got 0" in usage_error(
        ["ablate", "--out", bad, "--eval-data", str(tiny_store), "--copilot-data", str(tiny_store),
         "--train-steps", "0"])
    assert "store not found" in usage_error(["ablate", "--out", bad, "--eval-data", str(tmp_path / "no.zarr"),
                                             "--copilot-data", str(tiny_store)])
    assert not (tmp_path / "bad").exists()


def test_ablate_measures_evaluators_on_every_episode_of_a_test_store(tiny_store, tmp_path):
    from conftest import centerline_store

    from dsafe_agents.cli import main

    test = centerline_store(tmp_path / "test.zarr", episodes=2, max_steps=60, seed=500)
    out = tmp_path / "abl"
    missing = tmp_path / "none.zarr"
    base = ["ablate", "--out", str(out), "--eval-data", str(tiny_store), "--copilot-data", str(missing),
            "--train-steps", "2", "--batch-size", "8", "--encoder-steps", "2", "--encoder-images", "40",
            "--eval-windows", "4", "--tables", "4", "--no-progress"]
    # Table IV reads no expert store, so a missing one is no error; a missing test store is
    with pytest.raises(SystemExit):
        main([*base, "--test-data", str(missing)])
    assert main([*base, "--test-data", str(test)]) == 0
    ours = json.loads((out / "records" / "evaluator_diffusion_default.json").read_text())
    assert ours["episodes"] == [0, 1] and ours["tracks"] == 2  # every test episode, none of the training store's
    assert json.loads((out / "ablate.json").read_text())["config"]["test_data"] == str(test)
    md = (out / "tables.md").read_text()
    held = f"| Held command | {ours['hold_last_action_ADE']:.2f} | {ours['hold_last_action_AOE']:.2f} | 0 |"
    assert held in md and md.index("| BET |") < md.index(held)
