"""The exported ONNX policy beside NumpyPolicy: file size, inference time per state, agreement.

    python benchmarks/bench_onnx.py [--model MODEL.ducf] [--quick] [--out docs/measurements/onnx.json]

Exports the model file with `deploy.export.export_onnx` (without --model: the initial weights of seed 0,
written to a model file first; inference time does not depend on the values), then, single-threaded
(onnxruntime with one intra- and one inter-op thread, numpy's BLAS limited to one thread), takes the
median over --repeats of the time of --calls calls at each batch size: 1 (one vehicle) and 40 (one step
of an intersection at 2100 veh/lane/h), as microseconds per state. Agreement: the largest |Δ action|
over 10,000 states of a world run. Prints a table and writes the raw figures as JSON.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy loads its BLAS
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from _common import machine, print_table  # noqa: E402

BATCHES = (1, 40)


def per_state_us(run, states: np.ndarray, calls: int, repeats: int) -> float:
    """Median over `repeats` of the mean time per state (µs) of `calls` calls of run(states)."""
    run(states)  # warm up
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(calls):
            run(states)
        times.append((time.perf_counter() - started) / (calls * len(states)) * 1e6)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, help="a model file (default: seed 0's initial weights)")
    parser.add_argument("--quick", action="store_true", help="few calls and repeats: a smoke run, not a measurement")
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, help="write the raw figures as JSON here")
    args = parser.parse_args()
    calls, repeats = (50, 2) if args.quick else (args.calls, args.repeats)

    import onnx
    import onnxruntime as ort

    from common.codec import weights_to_wire
    from common.config import load_config
    from common.messages import GlobalModel
    from common.model_file import write_model_file
    from common.policy import NumpyPolicy, initial_arrays
    from deploy.export import INPUT, export_onnx, model_file_arrays
    from vehicle_interactor import World

    with tempfile.TemporaryDirectory() as tmp:
        model = args.model
        if model is None:
            model = write_model_file(Path(tmp) / "initial.ducf", GlobalModel(
                run_id="0" * 16, round=0, version=0, weights=weights_to_wire(initial_arrays(0)), strategy="density"))
        onnx_path = export_onnx(model, Path(tmp) / "policy.onnx")
        sizes = {"model_file_bytes": model.stat().st_size, "onnx_bytes": onnx_path.stat().st_size}
        arrays, _ = model_file_arrays(model)
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = 1, 1
        sess = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
    policy = NumpyPolicy(arrays, hidden=int(arrays["fc1.bias"].size))

    world, rng, seen = World(load_config(), [300.0, 2100.0], seed=31), np.random.default_rng(0), []
    while sum(len(s) for s in seen) < 10_000:
        exp = world.step("model+rule", model=lambda s: rng.uniform(-3, 3, len(s)), want_experience=True)
        if exp is not None:
            seen.append(exp.state)
    states = np.concatenate(seen)[:10_000]
    diff = float(np.abs(sess.run(None, {INPUT: states})[0][:, 0] - policy(states)).max())

    def onnx_run(x):
        return sess.run(None, {INPUT: x})

    timing = {name: {str(b): per_state_us(run, states[:b], calls, repeats) for b in BATCHES}
              for name, run in (("numpy", policy), ("onnxruntime", onnx_run))}
    result = {**sizes, "max_abs_diff": diff, "states_compared": int(len(states)), "per_state_us": timing,
              "batches": list(BATCHES), "calls": calls, "repeats": repeats, "quick": args.quick,
              "versions": {"numpy": np.__version__, "onnx": onnx.__version__, "onnxruntime": ort.__version__},
              "machine": machine(), "model": str(args.model) if args.model else "initial weights, seed 0"}
    print(f"# {result['machine']}; onnxruntime {ort.__version__}, {calls} calls × {repeats} repeats"
          + (" (quick: not a measurement)" if args.quick else ""))
    print(f"model file {sizes['model_file_bytes']} bytes, ONNX {sizes['onnx_bytes']} bytes; "
          f"max |Δ action| over {len(states)} states {diff:.2e} m/s²")
    print_table(["runtime", *[f"µs/state, batch {b}" for b in BATCHES]],
                [[name, *[f"{t[str(b)]:.2f}" for b in BATCHES]] for name, t in timing.items()])
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
