"""Markdown for report.md: numbers with their intervals, and sentences generated from the numbers.

Nothing here holds a verdict of its own: whether a difference is larger than the noise comes from
`stats.verdict`, whether a result is consistent with the paper from where the paper's value falls
against our interval, and whether a claim of the paper is borne out from those.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from experiments.runs import INDICATORS, LOWER_IS_BETTER
from experiments.stats import Estimate, verdict

NAMES = {"collision_ratio": "collision ratio", "discomfort_per_step": "disc/step", "mean_velocity": "v (m/s)"}
INDICATOR_HEADS = [f"{mode}: {NAMES[key]}" for mode in ("model", "model+rule") for key in INDICATORS]
# what a claim's state reads as: a bool (a plain fact, e.g. no collisions) or a directional comparison
STATES = {True: "reproduced", False: "**not reproduced**", None: "cannot tell (fewer than two runs on a side)",
          "reproduced": "reproduced", "contradicted": "**contradicted** (the opposite, beyond the noise)",
          "not shown": "**not reproduced**: within the noise", "cannot tell": "cannot tell (fewer than two runs on a side)"}


def _est(e: dict | Estimate) -> Estimate:
    return e if isinstance(e, Estimate) else Estimate.from_dict(e)


def digits_of(key: str) -> int:
    return 2 if key == "mean_velocity" else 3


def fmt(e: dict | Estimate, digits: int = 3, pct: bool = False) -> str:
    """'1.234 ± 0.056' (mean ± half the 95 % interval); percentages with pct; 'n = 1' without an interval."""
    e = _est(e)
    scale, unit = (100.0, " %") if pct else (1.0, "")
    if math.isnan(e.lo):
        return f"{e.mean * scale:.{digits}f}{unit} (n = {e.n}, no interval)"
    return f"{e.mean * scale:.{digits}f} ± {e.half_width * scale:.{digits}f}{unit}"


def interval(e: dict | Estimate, digits: int = 3, pct: bool = False) -> str:
    e = _est(e)
    scale = 100.0 if pct else 1.0
    if math.isnan(e.lo):
        return "no interval"
    return f"[{e.lo * scale:.{digits}f}, {e.hi * scale:.{digits}f}]"


def winner(e: dict | Estimate, key: str) -> str:
    """`stats.verdict` of a difference a − b of the indicator `key` ("a", "b", "noise" or "unknown")."""
    return verdict(_est(e), LOWER_IS_BETTER[key])


def outcome(side: str, a: str, b: str) -> str:
    return {"a": f"{a} better", "b": f"{b} better", "noise": "within the noise", "unknown": "no verdict"}[side]


def difference(what: str, a: str, b: str, e: dict | Estimate, lower_is_better: bool, digits: int = 3,
               pct: bool = False) -> str:
    """One sentence: the difference a − b with its Welch interval and whether it is larger than the noise."""
    e = _est(e)
    side = verdict(e, lower_is_better)
    tail = outcome(side, a, b) + (" (larger than the noise)" if side in ("a", "b") else "")
    return f"{what}: {a} − {b} = {fmt(e, digits, pct)} (95 % CI {interval(e, digits, pct)}, Welch, ≥ {e.n} runs a side): {tail}."


def comparison_table(first: str, rows: Sequence[tuple], a: str = "a", b: str = "b") -> str:
    """Rows (label, mode, indicator → difference a − b[, a's name, b's name]): each cell the difference
    (3 decimals, so that a difference beyond the noise never reads 0.00) and its verdict."""
    body = []
    for label, mode, diffs, *names in rows:
        na, nb = names or (a, b)
        body.append([label, mode, *(f"{fmt(diffs[key], 3)}: {outcome(winner(diffs[key], key), na, nb)}" for key in INDICATORS)])
    return table([first, "mode", *(f"{a} − {b}: {NAMES[key]}" for key in INDICATORS)], body)


def directional(sides: Sequence[str]) -> str:
    """A claim that side a is better, over several comparisons ("a", "b", "noise", "unknown" each):
    reproduced only if a is better beyond the noise in all of them, contradicted if b is in any."""
    if "b" in sides:
        return "contradicted"
    if not sides or "unknown" in sides:
        return "cannot tell"
    return "reproduced" if all(s == "a" for s in sides) else "not shown"


def tally(sides: Sequence[str], a: str, b: str, what: str) -> str:
    """'of 4 training densities: IL better beyond the noise in 3, RL in 0, within the noise in 1'."""
    return (f"of {len(sides)} {what}: {a} better beyond the noise in {sides.count('a')}, {b} in {sides.count('b')}, "
            f"within the noise in {sides.count('noise')}")


def against_paper(what: str, e: dict | Estimate, paper: float, digits: int = 2, pct: bool = True) -> str:
    """One sentence: our estimate beside the paper's value; consistent when the value is inside the interval."""
    e = _est(e)
    scale, unit = (100.0, " %") if pct else (1.0, "")
    head = f"{what}: {fmt(e, digits, pct)} here (95 % CI {interval(e, digits, pct)}), {paper * scale:.{digits}f}{unit} in the paper"
    if math.isnan(e.lo):
        return f"{head} — one run, no interval: cannot tell."
    if e.lo <= paper <= e.hi:
        return f"{head} — consistent (the paper's value is inside our interval)."
    return f"{head} — **differs**: ours is {'lower' if e.hi < paper else 'higher'}."


def claim(text: str, state: bool | str | None, evidence: str) -> str:
    """A paper's claim, whether our numbers bear it out (`STATES`), and the numbers."""
    return f"- The paper: {text} Here: {STATES[state]} — {evidence}"


def table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join(" --- " for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def indicator_cells(summary: dict) -> list[str]:
    """The six cells of `INDICATOR_HEADS` from a `runs.overall` dict."""
    return [fmt(summary[mode][key], digits_of(key)) for mode in ("model", "model+rule") for key in INDICATORS]
