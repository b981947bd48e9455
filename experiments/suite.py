"""`ducf experiment`: runs the paper's experiments as parts over one `Runner` and writes, into the output
folder, `results.json` (every figure's data, the profile, seeds, package versions and each part's wall
time), one PNG per paper figure and `report.md` (each result beside the paper's).

Each part is a module with `specs(profile)` (its training runs, for the progress bar), `run(runner)`
(→ a JSON-able result), `figures(result, out)` and `report(result)`. Parts share runs through the
runner (fl's and rl's local runs are il's). A part run into a folder that already has a results.json
replaces only its own entry there, so parts may be run one by one.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from common.runtime import event
from experiments import fl, il, rl_benchmark, rule_sweep, selection
from experiments.profile import Profile
from experiments.runs import Runner, versions

log = logging.getLogger("ducf.experiment")
PARTS = {"rule": rule_sweep, "il": il, "rl": rl_benchmark, "fl": fl, "selection": selection}  # the order of `all`


def clean(obj):
    """JSON-safe: NaN and ±inf become null (`stats.Estimate.from_dict` reads them back as NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    return obj


def load(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def unique_jobs(parts: list[str], profile: Profile) -> list[str]:
    """The names of the training runs the parts need, each once."""
    return list(dict.fromkeys(s.name for name in parts for s in PARTS[name].specs(profile)))


def run_parts(parts: list[str], out: Path, profile: Profile, config: Path | None = None, sets: list[str] | None = None,
              figures_to: Path | None = None, progress: bool = True) -> dict:
    """Run `parts` (names of PARTS) in order; returns the merged results (also written, after every part)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = load(out / "results.json")
    results.setdefault("parts", {})
    results.setdefault("runs", {})
    results["meta"] = {**results.get("meta", {}), "command": sys.argv, "versions": versions(),
                       "updated": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    started = time.monotonic()
    jobs = unique_jobs(parts, profile)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  disable=not progress, transient=False) as bar:
        task = bar.add_task(f"training runs ({', '.join(parts)})", total=len(jobs))
        runner = Runner(out, profile, config, list(sets or []), on_done=lambda name: bar.advance(task))
        for name in parts:
            part_started, before = time.monotonic(), dict(runner.timings)
            event(log, "experiment_part_started", part=name, profile=profile.name, seeds=profile.seeds)
            result = PARTS[name].run(runner)
            result["profile"] = profile.as_dict()
            result["config_sets"] = [*profile.run_sets(), *(sets or [])]
            result["figures"] = PARTS[name].figures(result, out)
            result["wall_s"] = round(time.monotonic() - part_started, 1)
            result["timings"] = {k: round(runner.timings[k] - before[k], 1) for k in runner.timings}
            results["parts"][name] = result
            results["runs"].update(runner.records)
            write(out, results)
            event(log, "experiment_part_done", part=name, wall_s=result["wall_s"], **result["timings"])
    results["meta"]["last_invocation"] = {"parts": parts, "wall_s": round(time.monotonic() - started, 1),
                                          "profile": profile.name, "seeds": profile.seeds}
    write(out, results)
    if figures_to is not None:
        copy_figures(results, out, figures_to)
    return results


def rerender(out: Path, figures_to: Path | None = None) -> dict:
    """report.md and every part's figures again from out/results.json, without running anything (after a
    change to the report or the plots)."""
    results = load(Path(out) / "results.json")
    if not results.get("parts"):
        raise FileNotFoundError(f"no results.json with parts in {out}")
    for name, result in results["parts"].items():
        result["figures"] = PARTS[name].figures(result, Path(out))
    write(Path(out), results)
    if figures_to is not None:
        copy_figures(results, Path(out), figures_to)
    return results


def write(out: Path, results: dict) -> None:
    """results.json and report.md, each written whole (a temporary file renamed over the old one)."""
    results = clean(results)
    for name, text in (("results.json", json.dumps(results, indent=1)), ("report.md", report(results))):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)


def copy_figures(results: dict, out: Path, dest: Path) -> list[Path]:
    dest.mkdir(parents=True, exist_ok=True)
    copied = [Path(shutil.copy2(out / f, dest / f)) for part in results["parts"].values() for f in part.get("figures", [])
              if (out / f).exists()]
    event(log, "figures_copied", to=str(dest), files=len(copied))
    return copied


def report(results: dict) -> str:
    """report.md: a header (profile, versions, what the time went to), then each part's section in order."""
    meta, parts = results.get("meta", {}), results.get("parts", {})
    v = meta.get("versions", {})
    lines = ["# DUCF experiments against the paper (Section V)\n",
             "Generated by `ducf experiment`; every number below comes from `results.json` beside this file. "
             "Each comparison is over independent training runs (seeds vary `learning.seed` and `vehicle.seed`): "
             "mean ± half the 95 % confidence interval (Student t; differences: Welch), and a difference counts "
             "only when its interval excludes 0.\n",
             f"Build: commit {v.get('commit')}{' with uncommitted changes' if v.get('uncommitted_changes') else ''}; "
             + ", ".join(f"{k} {v[k]}" for k in ("python", "numpy", "torch", "numba", "eclipse-zenoh") if v.get(k)) + ".\n",
             budget(parts)]
    for name in PARTS:
        if name in parts:
            lines.append(PARTS[name].report(parts[name]))
    return "\n".join(lines)


def budget(parts: dict) -> str:
    """Wall time per part and what it went to (training processes, DDPG, evaluation)."""
    rows = []
    for name in PARTS:
        if name not in parts:
            continue
        p, t = parts[name], parts[name].get("timings", {})
        prof = p.get("profile", {})
        rows.append(f"| {name} | {prof.get('name')} | {prof.get('seeds')} | {p.get('wall_s')} | {t.get('run_up_s', 0)} | "
                    f"{t.get('rl_train_s', 0)} | {t.get('evaluate_s', 0)} |")
    if not rows:
        return ""
    totals = {k: sum(parts[n].get("timings", {}).get(k, 0) for n in parts) for k in ("run_up_s", "rl_train_s", "evaluate_s")}
    wall = sum(parts[n].get("wall_s", 0) for n in parts)
    totals["other"] = max(0.0, wall - sum(totals.values()))
    top = max(totals, key=totals.get)
    what = {"run_up_s": "the training runs over real processes (`run_up`)", "rl_train_s": "DDPG training",
            "evaluate_s": "evaluating the final models", "other": "the rest (the rule sweep, figures, analysis)"}[top]
    share = totals[top] / wall if wall else 0.0
    head = ("## Budget\n\n| part | profile | seeds | wall (s) | training runs (s) | DDPG (s) | evaluation (s) |\n"
            "| --- | --- | ---: | ---: | ---: | ---: | ---: |\n")
    note = ("\n\nA part reuses runs an earlier part of the same invocation made (fl's and rl's local runs are il's), so "
            f"its own time can be small. In all: {wall:.0f} s, of which {what} took {totals[top]:.0f} s ({share:.0%}).\n")
    return head + "\n".join(rows) + note
