"""Experiment scripts: each prints what it measured and writes JSON (and PNG where a plot helps)."""
