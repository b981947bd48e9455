"""`ducf eval`: a model file evaluated per density and mode on held-out seeds; bad input exits 2."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from common.codec import weights_to_wire
from common.messages import GlobalModel
from common.model_file import write_model_file
from common.policy import initial_arrays
from deploy.cli import app

runner = CliRunner()


def model_file(tmp_path):
    msg = GlobalModel(run_id="0123456789abcdef", round=9, version=10, weights=weights_to_wire(initial_arrays(0)),
                      strategy="density")
    return write_model_file(tmp_path / "m.ducf", msg)


def test_eval_prints_one_row_per_density_and_mode(tmp_path):
    result = runner.invoke(app, ["eval", "--model", str(model_file(tmp_path)), "--densities", "300,900",
                                 "--modes", "rule,model", "--seeds", "2", "--seconds", "20", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert [(r["density"], r["mode"]) for r in rows] == [(300, "rule"), (300, "model"), (900, "rule"), (900, "model")]
    assert all(r["seeds"] == 2 and r["seconds"] == 20 and r["vehicles"] > 0 for r in rows)
    assert all(r["collided"] == 0 for r in rows if r["mode"] == "rule")


def test_eval_refuses_bad_input_with_exit_2(tmp_path):
    good = str(model_file(tmp_path))
    (tmp_path / "junk.ducf").write_bytes(b"not a model")
    for args, message in ((["--model", str(tmp_path / "missing.ducf")], "cannot read --model"),
                          (["--model", str(tmp_path / "junk.ducf")], "is not a DUCF model file"),
                          (["--model", good, "--modes", "fly"], "--modes must be among"),
                          (["--model", good, "--densities", "-5"], "--densities must be positive"),
                          (["--model", good, "--seeds", "0"], "--seeds must be")):
        result = runner.invoke(app, ["eval", *args])
        assert result.exit_code == 2 and message in result.output, (args, result.output)
