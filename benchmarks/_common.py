"""What bench_aggregator.py and bench_scale.py share: the repository on sys.path, /proc memory readings,
a markdown table printer and a line about the machine."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def proc_kb(pid: int, field: str = "VmRSS", source: str = "status") -> int | None:
    """One ``field: N kB`` line of /proc/<pid>/<source> (status: VmRSS, VmHWM; smaps_rollup: Pss), in kB;
    None once the process is gone (or the file is unreadable)."""
    try:
        with open(f"/proc/{pid}/{source}") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return None


def print_table(headers: list[str], rows: list[list]) -> None:
    """A markdown table (right-aligned), so a printed result can be pasted into README.md as it is."""
    print("| " + " | ".join(headers) + " |")
    print("| " + " | ".join("---:" for _ in headers) + " |")
    for row in rows:
        print("| " + " | ".join(str(cell) for cell in row) + " |")


def machine() -> str:
    """The core count and Python this benchmark ran on (figures on 2 cores are not figures on 16)."""
    return f"machine: {os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}"
