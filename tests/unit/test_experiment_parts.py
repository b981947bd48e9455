"""`ducf experiment`'s parts on synthetic run records: specs shared between parts, the pure readers,
every part's analysis, figures and report (verdicts generated from the numbers), the RL part against a
fake `experiments.rl`, the one-trainer aggregate that makes a local run local, and the command's checks."""

from __future__ import annotations

import json
import sys
import types
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from cloud_aggregator.strategies import DensityStrategy, FitResult, SamplesStrategy, UniformStrategy
from common.policy import initial_arrays
from deploy.cli import app
from experiments import fl, il, rl_benchmark, selection
from experiments.profile import QUICK
from experiments.runs import (
    RLSpec, Runner, federated_spec, fleet, local_spec, loss_curve, run_record, saving_curve,
)
from experiments.suite import clean, report, unique_jobs

PNG = b"\x89PNG\r\n\x1a\n"
DENSITIES = [300.0, 2100.0]
RULE_ROWS = [{"density": d, "mode": "rule", "collision_ratio": 0.0, "discomfort_per_step": 2.0, "mean_velocity": 12.5,
              "vehicles": 100, "collided": 0} for d in DENSITIES]


def record(name: str, disc: float, collisions: float = 0.1, velocity: float = 12.0, loss=(0.2, 0.02),
           generated: int = 1000, published: int = 1000) -> dict:
    """A run's record as `Runner.train` leaves it: model+rule never collides, discomfort `disc` (model+rule
    at 0.8 × that), trainer loss per round `loss`, one intersection's counters."""
    rows = []
    for d in DENSITIES:
        rows.append({"density": d, "mode": "model", "collision_ratio": collisions, "discomfort_per_step": disc,
                     "mean_velocity": velocity, "vehicles": 100, "collided": int(collisions * 100)})
        rows.append({"density": d, "mode": "model+rule", "collision_ratio": 0.0, "discomfort_per_step": 0.8 * disc,
                     "mean_velocity": velocity, "vehicles": 100, "collided": 0})
    episodes = [{"episode": e, "generated": generated * (e + 1) // len(loss), "uploaded": published * (e + 1) // len(loss),
                 "discarded": (generated - published) * (e + 1) // len(loss)} for e in range(len(loss))]
    return {"name": name, "failed": None, "evaluation": rows, "generated": generated, "uploaded": published,
            "published": published, "saving": (generated - published) / generated,
            "train": {"A": {"loss": [[r, v] for r, v in enumerate(loss)], "episodes": episodes}}}


def test_parts_share_runs_and_a_local_run_is_one_intersection_with_eta_1(monkeypatch):
    p = QUICK  # densities 300 and 2100, 2 seeds, p = 0 and 0.1
    monkeypatch.setattr(selection, "config_has", lambda dotted: False)
    fed_density = fl.fed_spec(p, "density", 0)
    assert fed_density.name == selection.spec(p, selection.discard(0.0), 0).name  # p = 0 is fl's density run
    assert fed_density.name != selection.spec(p, selection.discard(0.1), 0).name
    assert local_spec(300, 1).intersections == (("A", 300.0),) and "federation.server_lr=1" in local_spec(300, 1).sets()
    assert fleet([300, 900]) == (("A", 300.0), ("B", 900.0))
    jobs = unique_jobs(["il", "rl", "fl", "selection"], p)
    # 4 local runs (il's, shared by rl and fl), 4 DDPG, 3 strategies × 2 seeds, p = 0.1 × 2 seeds (p = 0 is fl's)
    assert len(jobs) == len(set(jobs)) == 4 + 4 + 6 + 2


@pytest.mark.parametrize("strategy", [DensityStrategy(), UniformStrategy(), SamplesStrategy()])
def test_one_trainer_aggregate_is_the_local_model_only_with_server_lr_1(strategy):
    """What a one-intersection run_up does at the cloud: η = 1 hands the trainer's model back unchanged,
    the default η = 0.9 pulls it 10 % back towards the previous global model."""
    start, local = initial_arrays(0), initial_arrays(1)
    only = [FitResult("A", local, density=300.0, samples=5000, train_loss=0.01)]
    same = strategy.aggregate_fit(start, only, server_lr=1.0).arrays
    assert all(np.array_equal(same[n], local[n]) for n in local)
    pulled = strategy.aggregate_fit(start, only, server_lr=0.9).arrays
    assert not np.array_equal(pulled["fc1.weight"], local["fc1.weight"])
    np.testing.assert_allclose(pulled["fc1.weight"], 0.1 * start["fc1.weight"] + 0.9 * local["fc1.weight"], rtol=1e-5, atol=1e-7)


def test_readers_of_a_run_summary():
    spec = federated_spec(fleet([300, 2100]), 1, **{"learning.discard_factor": 0.1})
    x = {"density": 300.0, "train_loss": [(0, 0.4), (1, 0.1)], "generated": 100, "uploaded": 90, "discarded": 10, "stored": 90}
    summary = {"intersections": {"A": x, "B": {**x, "train_loss": [(0, 0.2), (1, 0.05)]}}, "wall_s": 9.0, "exit_codes": {"aggregator": 0},
               "by_kind": {"experience": {"messages": 170}}, "rounds_completed": 2, "global_model": "m.ducf", "tiers": {}}
    eps = {"A": [{"episode": 0, "generated": 50, "uploaded": 45, "discarded": 5, "vehicles": 3}],
           "B": [{"episode": 0, "generated": 50, "uploaded": 40, "discarded": 10}, {"episode": 1, "generated": 100, "uploaded": 80, "discarded": 20}]}
    r = run_record(spec, summary, eps)
    assert r["failed"] is None and r["published"] == 170 and r["uploaded"] == 180
    assert r["saving"] == pytest.approx(30 / 200)  # from the watcher's count, not the vehicles' uploads
    assert loss_curve(r) == pytest.approx([0.3, 0.075])
    assert saving_curve(r) == pytest.approx([15 / 100])  # only episodes every intersection reported
    failed = run_record(spec, {**summary, "exit_codes": {"aggregator": 4}}, eps)
    assert "exit 4" in failed["failed"]


def test_il_analysis_report_and_figures(tmp_path):
    runs = {"300": [record(f"l300-{s}", 2.0 + 0.01 * s) for s in range(3)],
            "2100": [record(f"l2100-{s}", 1.0 + 0.01 * s, collisions=0.0) for s in range(3)]}
    result = il.analyse(runs, RULE_ROWS, DENSITIES, local_steps=60)
    # model+rule discomfort 0.8·disc against the rule's 2.0: reductions 0.2 (at 300) and 0.6 (at 2100)
    assert result["reduction"]["by_density"]["300"]["mean"] == pytest.approx(1 - 0.8 * 2.01 / 2.0)
    assert result["reduction"]["by_density"]["2100"]["mean"] == pytest.approx(1 - 0.8 * 1.01 / 2.0)
    assert result["model_rule_collided"] == 0 and result["loss"]["300"][-1]["x"] == 120
    text = il.report(clean(result))
    assert "## Imitation learning" in text and "55.71 % in the paper" in text
    assert "collision-free in all cases (model+rule). Here: reproduced" in text
    assert "only the model trained at low density collides (model alone, at 2100). Here: reproduced" in text
    assert il.figures(clean(result), tmp_path) == ["il_perf.png", "il_training.png"]
    assert all((tmp_path / f).read_bytes().startswith(PNG) for f in ("il_perf.png", "il_training.png"))


def test_fl_verdicts_follow_the_numbers():
    local = {"300": [record(f"l300-{s}", 3.0 + 0.01 * s) for s in range(3)]}
    fed = {"density": [record(f"d{s}", 1.0 + 0.01 * s, collisions=0.05, velocity=12.5 + 0.01 * s) for s in range(3)],
           "uniform": [record(f"u{s}", 2.0 + 0.01 * s, collisions=0.1 + 0.001 * s, velocity=12.0 + 0.01 * s) for s in range(3)],
           "samples": [record(f"s{s}", 1.0 + 0.3 * s) for s in range(3)]}
    result = fl.analyse(fed, local, RULE_ROWS, DENSITIES)
    text = fl.report(clean(result))
    assert "density-aware outperforms same-proportion (uniform) in all three indicators. Here: reproduced" in text
    # federated discomfort 1.01 against local 3.01: a 66 % reduction, far from the paper's 41.37 % with no spread
    assert result["discomfort_reduction"]["model"]["300"]["mean"] == pytest.approx(1 - 1.01 / 3.01)
    assert "**differs**: ours is higher" in text
    flipped = fl.report(clean(fl.analyse({**fed, "density": fed["uniform"], "uniform": fed["density"]}, local, RULE_ROWS, DENSITIES)))
    assert "in all three indicators. Here: **contradicted**" in flipped


def test_selection_counts_savings_and_the_adaptive_variant_is_data(monkeypatch, tmp_path):
    p = replace(QUICK, discard_factors=(0.0, 0.05, 0.1))
    monkeypatch.setattr(selection, "config_has", lambda dotted: False)
    assert [v.label for v in selection.variants(p)] == ["p = 0", "p = 0.05", "p = 0.1"]
    monkeypatch.setattr(selection, "config_has", lambda dotted: dotted == "learning.selection")
    assert selection.variants(p)[-1].overrides == {"learning.selection": "adaptive"}
    assert "selection=adaptive" in selection.spec(p, selection.variants(p)[-1], 0).name
    runs = {"p = 0": [record(f"a{s}", 1.0) for s in range(3)],
            "p = 0.05": [record(f"b{s}", 1.0, generated=1000, published=950 - s) for s in range(3)],
            "p = 0.1": [record(f"c{s}", 1.0, generated=1000, published=880 - s, loss=(0.2, 0.5)) for s in range(3)]}
    result = selection.analyse(runs, {"p = 0": 0.0, "p = 0.05": 0.05, "p = 0.1": 0.1}, local_steps=60, batch_size=48)
    v = result["variants"]
    assert v["p = 0.05"]["saving"]["mean"] == pytest.approx(1 - 949 / 1000) and v["p = 0.1"]["order_index"] == 4
    assert v["p = 0.1"]["loss_fell"] == 0 and v["p = 0"]["loss_fell"] == 3
    text = selection.report(clean(result))
    assert "a higher p brings less communication. Here: reproduced" in text
    assert "with p ≤ 10 % training still converges (last-round loss not above p = 0's beyond the noise). Here: **not reproduced**" in text
    assert "Communication saved at p = 0.1: 12.10 ± " in text and "12.80 % in the paper" in text
    assert selection.figures(clean(result), tmp_path) == ["save_loss.png", "save_ratio.png"]


def test_rl_part_against_a_fake_train_ddpg(monkeypatch, tmp_path):
    """The rl part drives whatever `experiments.rl.train_ddpg` returns through the evaluation; here a fake
    with the agreed API, so the part does not depend on the learner's progress."""
    import experiments

    calls = []

    def train_ddpg(cfg, density, episodes, seed, progress=None):
        calls.append((density, episodes, seed, cfg.episode_seconds))
        curve = [{"episode": e, "return": -1.0 + 0.1 * e + 0.01 * seed, "collisions": 0, "mean_velocity": 11.0,
                  "discomfort_per_step": 3.0, "actor_loss": float("nan") if e == 0 else 0.5, "critic_loss": 0.1, "wall_s": 0.1}
                 for e in range(episodes)]
        return types.SimpleNamespace(weights=initial_arrays(seed), curve=curve, config={"episodes": episodes, "episode_seconds": 10.0})

    fake = types.ModuleType("experiments.rl")
    fake.train_ddpg = train_ddpg
    monkeypatch.setitem(sys.modules, "experiments.rl", fake)
    monkeypatch.setattr(experiments, "rl", fake, raising=False)
    p = replace(QUICK, eval_seconds=5.0, rl_episodes=3)
    runner = Runner(tmp_path, p)
    for d in p.train_densities:  # the local IL runs it compares with, as if il had run them
        for s in range(p.seeds):
            runner.records[local_spec(d, s).name] = record(local_spec(d, s).name, 1.5)
    result = rl_benchmark.run(runner)
    assert sorted(calls) == [(d, 3, s, p.rl_episode_seconds) for d in p.train_densities for s in range(p.seeds)]
    assert runner.records[RLSpec(300.0, 1).name]["evaluation"][0]["mode"] == "model"
    assert [e["x"] for e in result["return"]["300"]] == [1, 2, 3]
    assert result["il_minus_rl"]["300"]["model"]["collision_ratio"]["n"] == p.seeds
    text = rl_benchmark.report(clean(result))
    assert "## RL benchmark" in text and "IL outperforms RL in safety (model alone). Here:" in text
    assert rl_benchmark.figures(clean(result), tmp_path) == ["rl_perf.png", "rl_training.png"]
    whole = report({"meta": {}, "parts": {"rl": clean({**result, "wall_s": 1.0, "timings": {"rl_train_s": 0.5}})}})
    assert whole.index("## Budget") < whole.index("## RL benchmark")
    json.dumps(clean(result), allow_nan=False)  # results.json is strict JSON


def test_experiment_command_refuses_bad_input_with_exit_2(tmp_path):
    runner = CliRunner()
    bad_part = runner.invoke(app, ["experiment", "everything", "--out", str(tmp_path)])
    assert bad_part.exit_code == 2 and "PART must be one of" in bad_part.output
    bad_set = runner.invoke(app, ["experiment", "rule", "--quick", "--out", str(tmp_path), "--set", "learning.lr=-1"])
    assert bad_set.exit_code == 2
    assert not (tmp_path / "results.json").exists()


def test_a_part_run_into_a_folder_replaces_only_its_entry(tmp_path):
    """The rule part (no training: a few seconds) into a folder whose results.json already holds fl."""
    from experiments.suite import run_parts

    local = {"300": [record(f"l300-{s}", 3.0 + 0.01 * s) for s in range(3)]}
    fed = {st: [record(f"{st}{s}", 1.0 + 0.01 * s) for s in range(3)] for st in fl.STRATEGIES}
    earlier = {"meta": {"versions": {}}, "parts": {"fl": {**fl.analyse(fed, local, RULE_ROWS, DENSITIES), "wall_s": 5.0}},
               "runs": {"l300-0": local["300"][0]}}
    (tmp_path / "results.json").write_text(json.dumps(clean(earlier)))
    tiny = replace(QUICK, rule_seeds=2, rule_seconds=5.0, eval_densities=(300.0,))
    run_parts(["rule"], tmp_path, tiny, figures_to=tmp_path / "docs", progress=False)
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["parts"]) == {"fl", "rule"} and "l300-0" in results["runs"]
    assert results["parts"]["rule"]["profile"]["rule_seeds"] == 2 and results["meta"]["last_invocation"]["parts"] == ["rule"]
    text = (tmp_path / "report.md").read_text()
    assert text.index("## The rule") < text.index("## Federated against local training")
    assert (tmp_path / "docs" / "rule.png").read_bytes().startswith(PNG) and not (tmp_path / "docs" / "fl_perf.png").exists()


def test_report_only_rebuilds_from_results_json(tmp_path):
    runner = CliRunner()
    missing = runner.invoke(app, ["experiment", "all", "--report-only", "--out", str(tmp_path)])
    assert missing.exit_code == 2 and "no results.json" in missing.output
    runs = {"300": [record(f"l300-{s}", 2.0 + 0.01 * s) for s in range(2)]}
    part = {**il.analyse(runs, RULE_ROWS, DENSITIES, local_steps=60), "wall_s": 3.0}
    (tmp_path / "results.json").write_text(json.dumps(clean({"meta": {}, "parts": {"il": part}, "runs": {}})))
    done = runner.invoke(app, ["experiment", "all", "--report-only", "--out", str(tmp_path)])
    assert done.exit_code == 0, done.output
    assert "## Imitation learning" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "il_perf.png").read_bytes().startswith(PNG)
