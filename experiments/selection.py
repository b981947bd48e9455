"""Loss-aware experience selection (paper Section IV, Figs. save_loss and save_ratio, Table save_perf): one
federation (density strategy) per discard factor p, and per variant of the selection the vehicles offer.

The communication saved is counted from messages, not computed: the experiences the vehicles
generated (their counters) against the experience messages the router's watcher saw published;
the cumulative curve per episode comes from the vehicles' counters published with every episode's
metrics. The variants are data (`VARIANTS`): one that needs a config field (the adaptive selection,
`learning.selection`) is run only when the field exists.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from experiments.runs import (
    curve_estimates, federated_spec, fleet, loss_curve, ok, overall, per_run, saving_curve,
)
from experiments.stats import mean_ci, welch

# Section V-C and Table save_perf: saving, and per mode (collision ratio, discomfort, velocity)
PAPER_SAVING = {0.01: 0.0044, 0.02: 0.0165, 0.05: 0.056, 0.1: 0.128}
PAPER_SAVE_PERF = {
    0.01: {"model": (0.36, 21.55, 12.22), "model+rule": (0.0, 137.15, 12.21)},
    0.02: {"model": (0.39, 13.08, 12.06), "model+rule": (0.0, 113.23, 12.21)},
    0.05: {"model": (0.44, 11.11, 12.06), "model+rule": (0.0, 108.83, 12.19)},
    0.1: {"model": (0.42, 23.85, 12.24), "model+rule": (0.0, 130.83, 12.26)},
}


@dataclass(frozen=True)
class Variant:
    label: str
    overrides: dict = field(default_factory=dict)
    needs: str | None = None  # "section.key" of a config field the variant sets; skipped where it does not exist
    p: float | None = None  # the discard factor, for the paper's figures


def discard(p: float) -> Variant:
    return Variant(f"p = {p:g}", {"learning.discard_factor": float(p)}, p=float(p))


EXTRA_VARIANTS = (Variant("adaptive", {"learning.selection": "adaptive"}, needs="learning.selection"),)


def config_has(dotted: str) -> bool:
    """Whether DUCFConfig has the field `section.key` (in this build)."""
    from common.config import DUCFConfig

    section, _, key = dotted.partition(".")
    info = DUCFConfig.model_fields.get(section)
    return info is not None and key in getattr(info.annotation, "model_fields", {})


def variants(profile) -> list[Variant]:
    return [discard(p) for p in profile.discard_factors] + [v for v in EXTRA_VARIANTS if v.needs is None or config_has(v.needs)]


def spec(profile, variant: Variant, seed: int):
    return federated_spec(fleet(profile.train_densities), seed, **variant.overrides)


def specs(profile) -> list:
    return [spec(profile, v, s) for v in variants(profile) for s in range(profile.seeds)]


def run(runner) -> dict:
    p = runner.profile
    runs = {v.label: [runner.train(spec(p, v, s)) for s in range(p.seeds)] for v in variants(p)}
    batch = runner.eval_config().learning.batch_size
    return analyse(runs, {v.label: v.p for v in variants(p)}, p.local_steps, batch)


def analyse(runs: dict[str, list[dict]], ps: dict[str, float | None], local_steps: int, batch_size: int) -> dict:
    baseline = next((label for label, p in ps.items() if p == 0.0), None)

    def last_losses(rs):
        return [c[-1] for r in ok(rs) if (c := loss_curve(r))]

    out = {}
    for label, rs in runs.items():
        good, curves = ok(rs), [loss_curve(r) for r in ok(rs)]
        p = ps[label]
        row = {
            "p": p, "runs": [r["name"] for r in rs], "failed": [r["name"] for r in rs if r.get("failed")],
            "order_index": int(p * batch_size + 1e-9) if p is not None else None,  # ⌊p·B⌋ of Eq. 13
            "generated": [r["generated"] for r in good], "published": [r["published"] for r in good],
            "counts_agree": all(r["published"] == r["uploaded"] for r in good),
            "savings": [r["saving"] for r in good],
            "saving": mean_ci([r["saving"] for r in good]).as_dict() if good else None,
            "saving_curve": curve_estimates([saving_curve(r) for r in good], local_steps),
            "loss": curve_estimates(curves, local_steps),
            "loss_first": mean_ci([c[0] for c in curves if c]).as_dict() if any(curves) else None,
            "loss_last": mean_ci([c[-1] for c in curves if c]).as_dict() if any(curves) else None,
            "loss_fell": sum(1 for c in curves if len(c) > 1 and c[-1] < c[0]), "loss_runs": len(curves),
            "overall": overall(rs),
        }
        if baseline and label != baseline and ok(runs[baseline]) and good:
            if last_losses(rs) and last_losses(runs[baseline]):
                row["loss_last_minus_p0"] = welch(last_losses(rs), last_losses(runs[baseline])).as_dict()
            row["minus_p0"] = {mode: {key: welch(per_run(rs, mode, key), per_run(runs[baseline], mode, key)).as_dict()
                                      for key in ("collision_ratio", "discomfort_per_step")} for mode in ("model", "model+rule")}
        out[label] = row
    return {"variants": out, "baseline": baseline, "batch_size": batch_size}


def figures(result: dict, out: Path) -> list[str]:
    from experiments.plots import Panel, curves_figure

    vs = result["variants"]
    curves_figure(out / "save_loss.png", "Fig. save_loss: training loss with discard factor p",
                  [Panel("mean trainer loss over the intersections", "gradient steps", "loss",
                         {label: v["loss"] for label, v in vs.items()}, logy=True)])
    marks = {label: PAPER_SAVING[v["p"]] for label, v in vs.items() if v["p"] in PAPER_SAVING}
    curves_figure(out / "save_ratio.png", "Fig. save_ratio: cumulative communication saving (dashed: the paper's)",
                  [Panel("experiences not uploaded / generated, cumulative", "gradient steps (≈ episodes × local steps)",
                         "saving (%)", {label: v["saving_curve"] for label, v in vs.items()}, marks=marks, scale=100.0)])
    return ["save_loss.png", "save_ratio.png"]


def report(result: dict) -> str:
    from experiments.report import against_paper, claim, difference, directional, fmt, table, tally
    from experiments.stats import Estimate, verdict

    vs, base = result["variants"], result["baseline"]
    lines = ["## Loss-aware experience selection (Figs. save_loss, save_ratio, Table save_perf)\n",
             "One federation (density strategy) per variant. Saving = 1 − (experience messages the router's watcher "
             "saw published) / (experiences the vehicles generated), over the whole run. Figures: `save_loss.png`, "
             f"`save_ratio.png`. Eq. 13 takes the ⌊p·B⌋-th smallest batch loss, B = {result['batch_size']}.\n"]
    rows = []
    for label, v in vs.items():
        paper = PAPER_SAVING.get(v["p"])
        fell = f"{v['loss_fell']}/{v['loss_runs']}"
        vs_p0 = fmt(v["loss_last_minus_p0"], 4) if "loss_last_minus_p0" in v else "—"
        rows.append([label, "—" if v["order_index"] is None else v["order_index"], sum(v["generated"]), sum(v["published"]),
                     fmt(v["saving"], 2, pct=True) if v["saving"] else "—", f"{paper:.2%}" if paper else "—",
                     f"{fmt(v['loss_first'], 4)} → {fmt(v['loss_last'], 4)}" if v["loss_first"] else "—", fell, vs_p0])
    lines += [table(["variant", "⌊p·B⌋", "generated (all runs)", "published (watcher)", "saving", "paper", "loss first → last",
                     "last < first round", "last loss − p = 0's"], rows), ""]
    perf_rows = []
    for label, v in vs.items():
        if not v["overall"]:
            continue
        paper = PAPER_SAVE_PERF.get(v["p"], {})
        cells = [label]
        for i, key in enumerate(("collision_ratio", "discomfort_per_step", "mean_velocity")):
            for mode in ("model", "model+rule"):
                ref = f" ({paper[mode][i]:g})" if mode in paper else ""
                cells.append(fmt(v["overall"][mode][key], 2 if key == "mean_velocity" else 3) + ref)
        perf_rows.append(cells)
    lines += ["Table save_perf (paper's value in parentheses; the paper's rule is far rougher than this one, see the "
              "rule part):\n", table(["variant", "collision ratio: model", "model+rule", "disc/step: model", "model+rule",
                                      "v: model", "model+rule"], perf_rows), ""]
    for label, v in vs.items():
        if v["p"] in PAPER_SAVING and v["saving"]:
            lines.append("- " + against_paper(f"Communication saved at {label}", v["saving"], PAPER_SAVING[v["p"]]))
        if not v["counts_agree"]:
            lines.append(f"- At {label} the watcher's message count differs from the vehicles' upload counter.")
    # p values > 0 with the same ⌊p·B⌋ pick the same order statistic in Eq. 13 (p = 0 sets no threshold at all):
    # only steps that change what Eq. 13 computes are compared
    ordered, seen_index = [], set()
    for p, label in sorted((v["p"], label) for label, v in vs.items() if v["p"] is not None and v["saving"]):
        key = vs[label].get("order_index") if p > 0 else "none"
        if key not in seen_index:
            seen_index.add(key)
            ordered.append(label)
    if len(ordered) > 1:
        steps = [(b, a, welch(vs[b]["savings"], vs[a]["savings"])) for a, b in zip(ordered, ordered[1:])]
        sides = [verdict(e, lower_is_better=False) for *_, e in steps]
        lines.append(claim("a higher p brings less communication.", directional(sides),
                           tally(sides, "the higher p", "the lower p", "steps of ⌊p·B⌋ (p of equal ⌊p·B⌋ not compared)") + ":"))
        lines += ["  - " + difference("saving", b, a, e.as_dict(), False, 2, pct=True) for b, a, e in steps]
    # "converges": the last round's loss is not above p = 0's beyond the noise (a first round's loss is no
    # reference: it is measured on the little, easy experience of the first episode)
    up_to_10 = [(label, v) for label, v in vs.items() if v["p"] is not None and 0 < v["p"] <= 0.1 and "loss_last_minus_p0" in v]
    if up_to_10:
        sides = [verdict(Estimate.from_dict(v["loss_last_minus_p0"]), lower_is_better=True) for _, v in up_to_10]
        lines.append(claim("with p ≤ 10 % training still converges (last-round loss not above p = 0's beyond the noise).",
                           None if "unknown" in sides else "b" not in sides,
                           ", ".join(f"{label}: {fmt(v['loss_last_minus_p0'], 4)}" for label, v in up_to_10) + "."))
    collided = {label: v["overall"]["model+rule"]["collision_ratio"]["mean"] for label, v in vs.items() if v["overall"]}
    lines.append(claim("model+rule has 0 % collisions at every p (Table save_perf).", all(c == 0 for c in collided.values()),
                       ", ".join(f"{label}: {c:.4f}" for label, c in collided.items()) + "."))
    for label, v in vs.items():
        if "minus_p0" in v:
            lines.append("- " + difference("model collision ratio", label, base, v["minus_p0"]["model"]["collision_ratio"], True))
            lines.append("- " + difference("model+rule disc/step", label, base, v["minus_p0"]["model+rule"]["discomfort_per_step"], True))
    failed = [n for v in vs.values() for n in v["failed"]]
    if failed:
        lines.append(f"\nFailed runs (left out): {', '.join(failed)}.")
    return "\n".join(lines) + "\n"

