"""The figures of `ducf experiment` (matplotlib, Agg): a performance grid with the paper's axes and curves
with their confidence bands. Every point is a mean over runs with its 95 % interval (`stats.Estimate`
dicts); NaN bounds (one run) draw the mean alone."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from experiments.runs import INDICATORS
from experiments.stats import Estimate

AXIS = {"collision_ratio": "collision ratio", "discomfort_per_step": "discomfort (Σ j² / steps)",
        "mean_velocity": "mean velocity (m/s)"}
PANEL = {"collision_ratio": "safety", "discomfort_per_step": "discomfort", "mean_velocity": "efficiency"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bounds(estimates: Sequence[dict]) -> tuple[list[float], list[float], list[float]]:
    """Means, lower and upper bounds; the mean itself where there is no interval."""
    es = [Estimate.from_dict(e) for e in estimates]
    return ([e.mean for e in es], [e.mean if math.isnan(e.lo) else e.lo for e in es],
            [e.mean if math.isnan(e.hi) else e.hi for e in es])


def performance_figure(path: Path, title: str, densities: Sequence[float], series: dict[str, dict],
                       rule: dict | None, modes: Sequence[str], dashed: Sequence[str] = ()) -> Path:
    """A row per driving mode, a column per indicator (safety, discomfort, efficiency) against the
    evaluation density, one line per series (label → `runs.performance` dict; those in `dashed` dashed)
    and the rule in black."""
    plt = _pyplot()
    fig, axes = plt.subplots(len(modes), len(INDICATORS), figsize=(4.2 * len(INDICATORS), 3.2 * len(modes)), squeeze=False)
    for row, mode in zip(axes, modes):
        for ax, key in zip(row, INDICATORS):
            for label, perf in series.items():
                if mode in perf:
                    means, lo, hi = _bounds(perf[mode][key])  # every indicator is ≥ 0: so is the bar drawn
                    err = [[m - max(low, 0.0) for m, low in zip(means, lo)], [high - m for m, high in zip(means, hi)]]
                    ax.errorbar(densities, means, yerr=err, marker="o", markersize=3.5, capsize=3, label=label,
                                linestyle="--" if label in dashed else "-")
            if rule is not None:
                ax.plot(densities, rule[key], color="black", marker="s", markersize=3.5, label="rule")
            ax.set_xlabel("traffic density (veh/lane/hour)")
            ax.set_ylabel(AXIS[key])
            ax.set_title(f"{PANEL[key]} — {mode}", fontsize=10)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


@dataclass
class Panel:
    """One axes of curves: label → a list of estimates, each with its "x" (`runs.curve_estimates`)."""

    title: str
    xlabel: str
    ylabel: str
    series: dict[str, list[dict]]
    logy: bool = False
    marks: dict[str, float] = field(default_factory=dict)  # label → a reference level (the paper's), dashed
    scale: float = 1.0  # values are drawn × scale (100: fractions as percentages)


def curves_figure(path: Path, title: str, panels: Sequence[Panel]) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(max(7.5, 5.2 * len(panels)), 3.8), squeeze=False)
    for ax, panel in zip(axes[0], panels):
        for label, estimates in panel.series.items():
            if not estimates:
                continue
            x = [e["x"] for e in estimates]
            means, lo, hi = ([v * panel.scale for v in vs] for vs in _bounds(estimates))
            if panel.logy:  # a log axis cannot show a bound ≤ 0: the band stops a decade below the mean
                lo = [low if low > 0 else m / 10 for low, m in zip(lo, means)]
            line, = ax.plot(x, means, marker="o", markersize=3, label=label)
            ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.18, linewidth=0)
            if label in panel.marks:
                ax.axhline(panel.marks[label] * panel.scale, color=line.get_color(), linestyle="--", linewidth=0.9)
        if panel.logy:
            ax.set_yscale("log")
        ax.set_title(panel.title, fontsize=10)
        ax.set_xlabel(panel.xlabel)
        ax.set_ylabel(panel.ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    _pyplot().close(fig)
    return path
