import json

import pytest
from typer.testing import CliRunner

from deploy.cli import app

runner = CliRunner()


def test_sim_json_has_the_metric_names():
    result = runner.invoke(app, ["sim", "--density", "900", "--duration", "30", "--seed", "1", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    for key in ("vehicles", "collided", "collision_ratio", "mean_velocity", "discomfort_sum", "discomfort_per_step", "waiting", "density", "mode", "seed", "duration"):
        assert key in report
    assert report["density"] == 900 and report["mode"] == "rule" and report["seed"] == 1


def test_sim_table_and_trajectory(tmp_path):
    out = tmp_path / "t.csv"
    result = runner.invoke(app, ["sim", "--density", "600", "--duration", "20", "--trajectory", str(out), "--rule", "paper"])
    assert result.exit_code == 0 and "collision_ratio" in result.stdout
    assert out.read_text().startswith("time,vehicle_id,lane,position,x,y,speed,acceleration\n")


@pytest.mark.parametrize(
    "args,message",
    [
        (["--density", "-5"], "--density"),
        (["--mode", "fly"], "--mode"),
        (["--trajectory", "/nonexistent-dir/x.csv"], "cannot write"),
        (["--duration", "0"], "--duration"),
        (["--rule", "fancy"], "rule.variant"),
        (["--mode", "model"], "needs --model"),
        (["--set", "world.dt=-1"], "world.dt"),
    ],
)
def test_bad_values_get_a_one_line_error_and_exit_2(args, message):
    result = runner.invoke(app, ["sim", "--duration", "5", *args])
    assert result.exit_code == 2
    assert message in result.stderr and "Traceback" not in result.output
    assert len(result.stderr.strip().splitlines()) == 1
