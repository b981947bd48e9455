"""Cloud aggregator tier: weighting strategies, server step and round checkpoints.

What this module exports is the tier's public surface: deploy/ and experiments/ import these names from
``cloud_aggregator`` and never its submodules (pyproject.toml, [tool.importlinter]; docs/ARCHITECTURE.md,
"Who may import what"). Besides its messages, the aggregator documents one thing to the outside, its
checkpoint directory (``federation.checkpoint_dir``), which the launcher reads after a run:

- ``round-NNNNN.ducf``: the global model after round NNNNN, the newest few kept; `load_latest_checkpoint`
  returns the newest that validates (cloud_aggregator/checkpoint.py has the format);
- ``run_id`` (`RUN_ID_FILE`): the run's id, 16 hex digits and a newline, written before the first round
  and kept across restarts; every RoundStart, LocalUpdate and GlobalModel of the run carries it, which is
  how a watcher tells this run's messages from a stale or forged one's (`read_run_id`).
"""

from __future__ import annotations

import re
from pathlib import Path

from cloud_aggregator.checkpoint import Checkpoint, load_latest_checkpoint

RUN_ID_FILE = "run_id"
RUN_ID_PATTERN = re.compile(r"[0-9a-f]{16}")

__all__ = ["Checkpoint", "RUN_ID_FILE", "RUN_ID_PATTERN", "load_latest_checkpoint", "read_run_id"]


def read_run_id(checkpoint_dir: str | Path) -> str | None:
    """The run id in ``checkpoint_dir``; None while there is none (the aggregator has not started) or the
    file holds something else than an id."""
    try:
        text = (Path(checkpoint_dir) / RUN_ID_FILE).read_text().strip()
    except OSError:
        return None
    return text if RUN_ID_PATTERN.fullmatch(text) else None
