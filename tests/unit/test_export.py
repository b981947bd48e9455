"""`ducf export --onnx`: the ONNX graph drives like NumpyPolicy, needs no torch, and the command behaves."""

from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the ONNX export needs the onnx extra: pip install -e '.[onnx]'")
ort = pytest.importorskip("onnxruntime", reason="running the exported graph needs the onnx extra: pip install -e '.[onnx]'")

from typer.testing import CliRunner  # noqa: E402

from common.codec import weights_to_wire  # noqa: E402
from common.config import load_config  # noqa: E402
from common.messages import EdgeModel, GlobalModel  # noqa: E402
from common.model_file import write_model_file  # noqa: E402
from common.policy import NumpyPolicy, expected_shapes, initial_arrays  # noqa: E402
from deploy import cli  # noqa: E402
from deploy.export import INPUT, OPSET, export_onnx, policy_graph  # noqa: E402
from vehicle_interactor.world import World  # noqa: E402

RUN = "0123456789abcdef"


def weights(seed: int, hidden: int = 64) -> dict[str, np.ndarray]:
    """Initial weights with LayerNorm gains and biases away from 1 and 0, so every constant matters."""
    rng = np.random.default_rng(seed)
    arrays = initial_arrays(seed, hidden)
    for name in ("norm1.weight", "norm2.weight"):
        arrays[name] = rng.uniform(0.5, 1.5, hidden).astype(np.float32)
    for name in ("norm1.bias", "norm2.bias", "out.bias"):
        arrays[name] = rng.normal(0.0, 0.3, arrays[name].shape).astype(np.float32)
    return arrays


def world_states(n: int, features: str = "reservation") -> np.ndarray:
    """n states the world produces (both ends of the density range), as the vehicles would feed them."""
    cfg = load_config(overrides={"state.features": features})
    world, rng, out = World(cfg, [300.0, 2100.0], seed=21), np.random.default_rng(0), []
    while sum(len(s) for s in out) < n:
        exp = world.step("model+rule", model=lambda s: rng.uniform(-3, 3, len(s)), want_experience=True)
        if exp is not None:
            out.append(exp.state)
    return np.concatenate(out)[:n]


def session(path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("seed,features", [(0, "reservation"), (1, "paper"), (2, "reservation")])
def test_onnxruntime_actions_are_within_1e5_of_numpy_policy_on_10000_states(tmp_path, seed, features):
    arrays = weights(seed)
    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id=RUN, round=3, version=4, weights=weights_to_wire(arrays),
                                                              strategy="density", state_features=features))
    out = export_onnx(model, tmp_path / "policy.onnx")
    states = world_states(10_000, features)
    got = session(out).run(None, {INPUT: states})[0]
    want = NumpyPolicy(arrays)(states)
    assert got.shape == (10_000, 1) and got.dtype == np.float32
    assert np.abs(got[:, 0] - want).max() <= 1e-5
    assert want.std() > 0.05 and np.abs(want).max() <= 3  # the states exercise the policy (not one saturated value)
    wild = np.random.default_rng(seed).uniform(-250, 250, (2000, 24)).astype(np.float32)  # far outside any state
    assert np.abs(session(out).run(None, {INPUT: wild})[0][:, 0] - NumpyPolicy(arrays)(wild)).max() <= 1e-5
    one = session(out).run(None, {INPUT: states[:1]})[0]  # a single vehicle: the batch is dynamic
    assert one.shape == (1, 1) and abs(one[0, 0] - want[0]) <= 1e-5


def test_the_graph_is_the_documented_operators_at_opset_17_with_its_metadata(tmp_path):
    model = write_model_file(tmp_path / "e.ducf", EdgeModel(intersection="A", version=7, global_version=5,
                                                            weights=weights_to_wire(weights(3))))
    proto = onnx.load(str(export_onnx(model, tmp_path / "p.onnx")))
    assert [o.version for o in proto.opset_import if o.domain == ""] == [OPSET]
    ops = [n.op_type for n in proto.graph.node]
    assert ops == ["Gemm", "LayerNormalization", "Relu", "Gemm", "LayerNormalization", "Relu", "Gemm", "Tanh", "Mul"]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["state_features"] == "reservation" and meta["global_version"] == "5" and meta["hidden"] == "64"
    assert proto.SerializeToString() == policy_graph(weights(3), metadata={
        "state_features": "reservation", "global_version": "5", "source": "e.ducf"}).SerializeToString()  # pure
    with pytest.raises(ValueError):
        policy_graph(weights(3), opset=16)


def test_a_narrower_policy_exports_with_its_own_width(tmp_path):
    arrays = weights(4, hidden=16)
    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id=RUN, round=0, version=1, weights=weights_to_wire(arrays),
                                                              strategy="density"))
    states = world_states(500)
    got = session(export_onnx(model, tmp_path / "p.onnx")).run(None, {INPUT: states})[0][:, 0]
    assert np.abs(got - NumpyPolicy(arrays, hidden=16)(states)).max() <= 1e-5
    assert {k: v.shape for k, v in arrays.items()} == expected_shapes(16)


def test_the_export_path_runs_without_torch(tmp_path):
    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id=RUN, round=0, version=1,
                                                              weights=weights_to_wire(weights(5)), strategy="density"))
    probe = ("import sys; sys.modules['torch'] = None\n"  # any import of torch now fails
             "from deploy.cli import app\n"
             f"app(['export', '--onnx', {str(tmp_path / 'p.onnx')!r}, '--model', {str(model)!r}])")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, PYTHONPATH=os.getcwd()))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "opset 17" in r.stdout and (tmp_path / "p.onnx").stat().st_size > 20_000


def test_ducf_export_command_writes_the_file_and_refuses_bad_models_in_one_line(tmp_path, monkeypatch):
    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id=RUN, round=0, version=1,
                                                              weights=weights_to_wire(weights(6)), strategy="density"))
    r = CliRunner().invoke(cli.app, ["export", "--onnx", str(tmp_path / "out" / "p.onnx"), "--model", str(model)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "out" / "p.onnx").exists() and "input 'state' [n, 24]" in r.output
    (tmp_path / "junk.ducf").write_bytes(b"not a model")
    bad = CliRunner().invoke(cli.app, ["export", "--onnx", str(tmp_path / "q.onnx"), "--model", str(tmp_path / "junk.ducf")])
    assert bad.exit_code == 2 and "junk.ducf" in bad.output and not (tmp_path / "q.onnx").exists()
    missing = CliRunner().invoke(cli.app, ["export", "--onnx", str(tmp_path / "q.onnx"), "--model", str(tmp_path / "none.ducf")])
    assert missing.exit_code == 2 and "none.ducf" in missing.output
    real = cli.importlib.util.find_spec  # without onnx the command is hidden and says how to get it
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    assert "export" not in cli.LazyCommands().list_commands(None)
    refused = CliRunner().invoke(cli.app, ["export", "--onnx", "x.onnx", "--model", str(model)])
    assert refused.exit_code == 2 and "ducf[onnx]" in refused.output


def test_the_readme_lines_drive_with_an_exported_model(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium", reason="the README's lines drive the Gymnasium environment: pip install -e '.[rl]'")
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    code = readme.split("Driving with the exported model:\n\n```python\n", 1)[1].split("```", 1)[0]
    assert len(code.strip().splitlines()) == 5
    model = write_model_file(tmp_path / "m.ducf", GlobalModel(run_id=RUN, round=0, version=1,
                                                              weights=weights_to_wire(weights(7)), strategy="density"))
    export_onnx(model, tmp_path / "policy.onnx")
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["terminated"] or scope["truncated"]
    assert scope["info"]["exited"] or scope["info"]["collided"]
