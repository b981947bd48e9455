"""SUMO as a second simulator: the network is DUCF's geometry, DUCF's control drives SUMO through the world's
own state and rule code, SUMO's collisions are counted, SUMO's own junctions run, and the commands take
--backend sumo. Each SUMO run here is a few simulated seconds."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from common.codec import weights_to_wire
from common.config import load_config
from common.messages import GlobalModel
from common.model_file import write_model_file
from common.policy import initial_arrays
from vehicle_interactor.geometry import lane_xy
from vehicle_interactor.sumo_backend import DIRECTION, positions_from_front

pytest.importorskip("libsumo", reason="SUMO is an optional extra: pip install 'ducf[sumo]'")
pytest.importorskip("sumo", reason="netconvert comes with eclipse-sumo: pip install 'ducf[sumo]'")

from deploy.cli import app  # noqa: E402
from vehicle_interactor.sumo_backend import (JunctionWorld, SumoSim, SumoWorld, lane_position, network_spec,  # noqa: E402
                                             run_sumo)
from vehicle_interactor.sumo_network import build_network  # noqa: E402
from vehicle_interactor.world import World  # noqa: E402

CFG = load_config()
W = CFG.world


def test_positions_from_front_inverts_the_world_geometry():
    rng = np.random.default_rng(0)
    lane = rng.integers(0, 4, 200)
    position = rng.uniform(-20, 160, 200)
    x, y = lane_xy(lane, position, W.conflict_offset)  # the vehicle's centre in DUCF's plane
    front = np.stack([x, y], axis=1) + 0.5 * W.vehicle_length * DIRECTION[lane]
    got = positions_from_front(lane, front[:, 0], front[:, 1], 0.0, 0.0, W.vehicle_length)
    np.testing.assert_allclose(got, position, atol=1e-9)


def test_network_has_the_world_lanes_and_conflict_points(tmp_path):
    net = build_network(tmp_path, network_spec(W, "priority", 1)).read_text()
    o = W.conflict_offset
    shapes = dict(re.findall(r'<lane id="(:j0_c_\d_0)"[^>]*shape="([^"]+)"', net))
    assert len(shapes) == 4  # one straight movement per approach, no turns
    lines = [np.array([[float(v) for v in p.split(",")] for p in s.split()]) for s in shapes.values()]
    for line in lines:  # each through lane is a straight line 5 m off an axis
        assert np.allclose(line[:, 0], line[0, 0]) or np.allclose(line[:, 1], line[0, 1])
        assert np.isclose(abs(line[0, 0] if np.allclose(line[:, 0], line[0, 0]) else line[0, 1]), o)
    vertical = sorted(line[0, 0] for line in lines if np.allclose(line[:, 0], line[0, 0]))
    horizontal = sorted(line[0, 1] for line in lines if np.allclose(line[:, 1], line[0, 1]))
    assert vertical == [-o, o] and horizontal == [-o, o]  # so they cross at (±5, ±5), DUCF's conflict points
    assert 'type="priority"' in net


def test_a_vehicle_appears_where_it_was_put_and_sumo_reports_a_junction_collision():
    with SumoSim(W, 1, "priority", seed=0) as sim:
        # N→S meets E→W at its first conflict point (+o), where E→W is at −o: start them 2·o apart so they meet
        sim.add("a", 0, 0, 40.0, 10.0, controlled=True)
        sim.add("b", 0, 2, 40.0 - 2 * W.conflict_offset, 10.0, controlled=True)
        sim.step()
        position, speed = sim.read(["a", "b"], np.array([0, 0]), np.array([0, 2]))
        np.testing.assert_allclose(position, [40.0, 40.0 - 2 * W.conflict_offset], atol=1e-9)
        np.testing.assert_allclose(speed, [10.0, 10.0])
        hits = set()
        for _ in range(45):
            for sid in ("a", "b"):
                sim.sim.vehicle.setSpeed(sid, 10.0)
            hits |= sim.step()
        assert hits == {"a", "b"}
        assert lane_position(150.0, sim.spec.approach_length, W.vehicle_length) == pytest.approx(11.0)


def test_the_rule_in_sumo_is_the_world_step_for_step():
    """The shared code path: the same arrivals, entries, states and actions; SUMO's positions equal Eq. 1's."""
    seeds = [101, 102]
    ducf = World(CFG, [2100.0] * 2, seed=seeds, engine="numpy")
    with SumoWorld(CFG, [2100.0] * 2, seed=seeds) as sumo:
        for _ in range(250):
            a = ducf.step("rule", want_experience=True)
            b = sumo.step("rule", want_experience=True)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a.vehicle_id, b.vehicle_id)
                np.testing.assert_allclose(b.state, a.state, atol=1e-4)  # float32 states of positions equal to 1e-12
                np.testing.assert_allclose(b.rule_action, a.rule_action, atol=1e-6)
        rows = sumo.sumo_metrics()
        for got, want in zip(rows, ducf.metrics()):
            assert got["completed"] > 5 and got["collided"] == 0 and got["sumo_collided"] == 0
            assert got["max_position_error"] < 1e-9
            for key in ("vehicles", "completed", "collided"):
                assert got[key] == want[key]
            for key in ("mean_velocity", "discomfort_per_step"):
                assert got[key] == pytest.approx(want[key], rel=1e-9)
        assert sumo.sim.present() > set()  # vehicles that left control still drive SUMO's exit legs


def test_the_state_from_sumo_positions_is_the_world_state():
    """Vehicles put into SUMO at chosen DUCF positions: the state the SUMO world builds from what it reads back
    equals the state the world builds from those positions directly."""
    ducf = World(CFG, [900.0], seed=7, engine="numpy")
    for _ in range(150):
        ducf.step("rule")
    with SumoWorld(CFG, [900.0], seed=7) as sumo:
        for _ in range(150):
            sumo.step("rule")
        f, g = sumo.fleet, ducf.fleet
        assert f.active.sum() >= 3
        np.testing.assert_array_equal(f.active, g.active)
        np.testing.assert_allclose(f.position[f.active], g.position[g.active], atol=1e-9)
        a, b = ducf.observe(), sumo.observe()
        np.testing.assert_allclose(b.state, a.state, atol=1e-4)
        ducf.advance(a.rule_action)
        sumo.advance(b.rule_action)


def test_model_modes_run_in_sumo_and_eval_reports_sumo_rows():
    weights = initial_arrays(3)
    rows, delays = run_sumo(CFG, [900.0], [101], 15.0, mode="model+rule", model=_policy(weights))
    assert rows[0]["vehicles"] > 0 and rows[0]["mean_delay"] >= 0
    assert rows[0]["max_position_error"] < 1e-9  # SUMO put every vehicle where Eq. 1 did, entries included
    assert delays[0].size == rows[0]["completed"]
    with pytest.raises(ValueError, match="mode must be one of"):
        run_sumo(CFG, [900.0], [101], 1.0, mode="dagger")


@pytest.mark.parametrize("junction", ["priority", "traffic_light", "allway_stop"])
def test_sumo_junctions_run_without_ducf_control(junction):
    rows, delays = run_sumo(CFG, [900.0], [101], 25.0, junction=junction)
    r = rows[0]
    assert r["vehicles"] > 5 and r["completed"] > 0 and r["sumo_collided"] == 0
    assert (delays[0] >= -1e-9).all()  # nobody beats the free-flow time
    if junction == "allway_stop":  # every vehicle stops at the line: far slower than DUCF's ≈ 12.5 m/s
        assert r["mean_velocity"] < 10.0 and r["mean_delay"] > 3.0


def test_eval_and_sim_take_backend_sumo(tmp_path):
    msg = GlobalModel(run_id="0123456789abcdef", round=9, version=10, weights=weights_to_wire(initial_arrays(0)),
                      strategy="density")
    model = write_model_file(tmp_path / "m.ducf", msg)
    runner = CliRunner()
    result = runner.invoke(app, ["eval", "--model", str(model), "--backend", "sumo", "--densities", "900",
                                 "--modes", "rule,model", "--seeds", "1", "--seconds", "15", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert [r["mode"] for r in rows] == ["rule", "model"] and all(r["backend"] == "sumo" for r in rows)
    assert rows[0]["collided"] == 0 and rows[0]["vehicles"] > 0
    result = runner.invoke(app, ["sim", "--backend", "sumo", "--junction", "traffic_light", "--duration", "10", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["mode"] == "traffic_light"
    for args, message in ((["sim", "--backend", "carla"], "--backend must be one of"),
                          (["sim", "--junction", "allway_stop"], "--junction needs --backend sumo"),
                          (["sim", "--backend", "sumo", "--mode", "dagger"], "--backend sumo drives")):
        result = runner.invoke(app, args)
        assert result.exit_code == 2 and message in result.output, (args, result.output)


def _policy(weights):
    from common.policy import NumpyPolicy

    return NumpyPolicy(weights)


def test_the_comparison_writes_every_seed_and_a_table(tmp_path):
    from experiments.sumo_compare import cells, main

    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id="0123456789abcdef", round=1, version=2,
                                                              weights=weights_to_wire(initial_arrays(1)), strategy="density"))
    out = tmp_path / "cmp.json"
    main(["--model", str(model), "--densities", "900", "--seeds", "2", "--seconds", "8", "--out", str(out)])
    data = json.loads(out.read_text())
    assert [(r["simulator"], r["controller"]) for r in data["results"]] == cells()
    for r in data["results"]:
        assert [s["seed"] for s in r["seeds"]] == [101, 102] and r["summary"]["vehicles"] > 0
        assert r["summary"]["mean_velocity"]["n"] == 2
    by = {(r["simulator"], r["controller"]): r for r in data["results"]}
    assert by["ducf", "rule"]["seeds"][0]["vehicles"] == by["sumo", "rule"]["seeds"][0]["vehicles"]  # the same demand
