"""`ducf experiment all --quick` end to end, as a real subprocess: every part trains over real tier
processes, and every output is there and well formed (results.json, one PNG per figure, report.md)."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

# about 10 minutes: every part trains over real processes, the vehicle interactors on the compiled engine
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.usefixtures("compiled_kernels")]
ROOT = Path(__file__).resolve().parents[2]
FIGURES = {"rule": ["rule.png"], "il": ["il_perf.png", "il_training.png"], "rl": ["rl_perf.png", "rl_training.png"],
           "fl": ["fl_perf.png"], "selection": ["save_loss.png", "save_ratio.png"]}
SECTIONS = ["## Budget", "## The rule", "## Imitation learning (Fig. IL_perf)", "## RL benchmark (Fig. RL_perf)",
            "## Federated against local training (Fig. FL_perf)",
            "## Loss-aware experience selection (Figs. save_loss, save_ratio, Table save_perf)"]


def assert_png(path: Path) -> None:
    """The signature, then an IHDR chunk whose CRC matches and whose size is not zero."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    length, kind = struct.unpack(">I4s", data[8:16])
    assert kind == b"IHDR" and length == 13, path
    width, height = struct.unpack(">II", data[16:24])
    (crc,) = struct.unpack(">I", data[29:33])
    assert width > 100 and height > 100 and crc == zlib.crc32(data[12:29]), path
    assert data.endswith(b"IEND\xaeB`\x82"), path


def strict_json(text: str):
    def refuse(name):
        raise ValueError(f"results.json holds {name}")

    return json.loads(text, parse_constant=refuse)


def test_experiment_all_quick_writes_every_output(tmp_path):
    out, figs = tmp_path / "exp", tmp_path / "figures"
    run = subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", "all", "--quick", "--out", str(out),
                          "--figures-to", str(figs)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    results = strict_json((out / "results.json").read_text())
    meta = results["meta"]
    assert meta["versions"]["numpy"] and meta["versions"]["torch"] and meta["last_invocation"]["parts"] == list(FIGURES)
    assert set(results["parts"]) == set(FIGURES)
    for name, files in FIGURES.items():
        part = results["parts"][name]
        assert part["figures"] == files and part["wall_s"] > 0, name
        assert part["profile"]["name"] == "quick" and part["profile"]["seeds"] == 2, name
        for f in files:
            assert_png(out / f)
            assert (figs / f).read_bytes() == (out / f).read_bytes()
    runs = results["runs"]
    assert runs and not [n for n, r in runs.items() if r.get("failed")]
    trained = [r for r in runs.values() if "train" in r]
    assert all(r["rounds_completed"] == 2 and r["evaluation"] for r in trained)
    assert {r["seed"] for r in trained} == {0, 1}
    sel = results["parts"]["selection"]["variants"]
    assert sel["p = 0"]["saving"]["mean"] == 0 and sel["p = 0.1"]["saving"]["mean"] > 0  # counted on the wire
    assert all(v["counts_agree"] for v in sel.values())
    il = results["parts"]["il"]
    assert set(il["perf"]) == {"300", "2100"} and il["loss"]["300"]
    assert set(results["parts"]["fl"]["strategy_differences"]) == {"density − uniform", "density − samples", "uniform − samples"}
    report = (out / "report.md").read_text()
    positions = [report.index(s) for s in SECTIONS]
    assert positions == sorted(positions)
    assert "nan" not in report.lower().replace("nanoseconds", "")
