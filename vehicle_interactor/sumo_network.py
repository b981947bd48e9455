"""DUCF's intersection as a SUMO network: nodes, edges and connections written as plain XML, built by netconvert.

Why a module of its own: two users build the same junction — the speed benchmark
(``benchmarks/sumo_scenario.py``: copies of an ``unregulated`` junction, timed) and the SUMO backend
(``vehicle_interactor/sumo_backend.py``: DUCF's control and SUMO's own junction types, compared). This
module only writes files and runs netconvert; it imports neither libsumo nor traci, so it loads wherever
the ``eclipse-sumo`` wheel (which ships netconvert) is installed, or netconvert is on PATH.

The geometry is DUCF's (``vehicle_interactor/geometry.py``): one lane per approach, straight movements only
(N→S, S→N, E→W, W→E, the order of DUCF's lanes 0…3), right-hand traffic, each lane's centre line
``lane_offset`` to the right of the road's axis (5 m in DUCF, so the conflict points lie at (±5, ±5)).
Each approach starts ``approach_length`` from the junction centre along its path and the exit leg runs
``exit_length`` beyond it. Edges get explicit straight shapes through the offset lines, so SUMO's internal
lanes are the same straight paths and cross where DUCF's conflict points are.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

JUNCTION_TYPES = ("unregulated", "priority", "traffic_light", "allway_stop", "right_before_left")


@dataclass(frozen=True)
class Approach:
    """One straight movement: its name (where it comes from), the exit's name and the unit vector of travel."""

    name: str  # "n" = comes from the north, travels south
    exit_name: str
    dx: float
    dy: float


# In DUCF's lane order: 0 = N→S, 1 = S→N, 2 = E→W, 3 = W→E.
APPROACHES = (
    Approach("n", "s", 0.0, -1.0),
    Approach("s", "n", 0.0, 1.0),
    Approach("e", "w", -1.0, 0.0),
    Approach("w", "e", 1.0, 0.0),
)
DIRECTION = np.array([[a.dx, a.dy] for a in APPROACHES])  # (4, 2) unit vectors of travel per DUCF lane


@dataclass(frozen=True)
class NetworkSpec:
    """What the network looks like. ``major_lanes``: for a ``priority`` junction, the DUCF lanes of the major
    road (SUMO needs one; by default N–S, lanes 0 and 1, get edge priority 2 and E–W priority 1)."""

    approach_length: float = 160.0  # m, start of an approach edge to the junction centre
    exit_length: float = 50.0  # m, junction centre to the end of the exit leg
    lane_offset: float = 5.0  # m, lane centre line to the road's axis
    lane_width: float = 3.2  # m, SUMO's default
    speed: float = 13.0  # m/s, the lanes' speed limit
    junction_type: str = "priority"
    n_junctions: int = 1
    copy_spacing: float = 1000.0  # m between the centres of disconnected copies
    major_lanes: tuple[int, ...] = (0, 1)

    def __post_init__(self) -> None:
        if self.junction_type not in JUNCTION_TYPES:
            raise ValueError(f"unknown junction type {self.junction_type!r}; expected one of {', '.join(JUNCTION_TYPES)}")
        if self.n_junctions < 1:
            raise ValueError("n_junctions must be ≥ 1")


def approach_edge(j: int, lane: int) -> str:
    return f"j{j}_{APPROACHES[lane].name}_app"


def exit_edge(j: int, lane: int) -> str:
    return f"j{j}_{APPROACHES[lane].exit_name}_exit"


def route_id(j: int, lane: int) -> str:
    return f"r{j}_{APPROACHES[lane].name}"


def copy_centre(j: int, n_junctions: int, spacing: float = 1000.0) -> tuple[float, float]:
    """Copies on a square grid, far enough apart that their legs never touch."""
    side = int(np.ceil(np.sqrt(n_junctions)))
    return (j % side) * spacing, (j // side) * spacing


def _xy(x: float, y: float) -> str:
    return f"{x:.2f},{y:.2f}"


def junction_xml(j: int, cx: float, cy: float, spec: NetworkSpec) -> tuple[list[str], list[str], list[str]]:
    """Nodes, edges and connections of copy ``j`` centred at (cx, cy).

    Each movement is a straight line offset ``lane_offset`` to the right of the centre line, drawn with an
    explicit edge shape so the two directions of an arm lie side by side, not on top of each other.
    """
    c = f"j{j}_c"
    nodes = [f'  <node id="{c}" x="{cx:.2f}" y="{cy:.2f}" type="{spec.junction_type}"/>']
    edges, conns = [], []
    for lane, a in enumerate(APPROACHES):
        # the right of the direction of travel (dx, dy) is (dy, -dx)
        ox, oy = cx + a.dy * spec.lane_offset, cy - a.dx * spec.lane_offset
        start = (ox - a.dx * spec.approach_length, oy - a.dy * spec.approach_length)
        mid = (ox, oy)
        end = (ox + a.dx * spec.exit_length, oy + a.dy * spec.exit_length)
        n_in, n_out = f"j{j}_{a.name}_in", f"j{j}_{a.exit_name}_out"
        nodes.append(f'  <node id="{n_in}" x="{start[0]:.2f}" y="{start[1]:.2f}" type="dead_end"/>')
        nodes.append(f'  <node id="{n_out}" x="{end[0]:.2f}" y="{end[1]:.2f}" type="dead_end"/>')
        priority = 2 if lane in spec.major_lanes else 1
        common = f'numLanes="1" speed="{spec.speed:g}" width="{spec.lane_width:g}" priority="{priority}" spreadType="center"'
        edges.append(f'  <edge id="{approach_edge(j, lane)}" from="{n_in}" to="{c}" {common} shape="{_xy(*start)} {_xy(*mid)}"/>')
        edges.append(f'  <edge id="{exit_edge(j, lane)}" from="{c}" to="{n_out}" {common} shape="{_xy(*mid)} {_xy(*end)}"/>')
        conns.append(f'  <connection from="{approach_edge(j, lane)}" to="{exit_edge(j, lane)}"/>')
    return nodes, edges, conns


def sumo_tool(name: str) -> str:
    """A SUMO program (netconvert, sumo) from the eclipse-sumo wheel (SUMO_HOME/bin), else from PATH."""
    try:
        import sumo

        candidate = Path(sumo.SUMO_HOME) / "bin" / name
        if candidate.exists():
            return str(candidate)
    except ImportError:
        pass
    found = shutil.which(name)
    if not found:
        raise RuntimeError(f"{name} not found: pip install eclipse-sumo (or pip install 'ducf[sumo]')")
    return found


def build_network(workdir: Path, spec: NetworkSpec = NetworkSpec()) -> Path:
    """Write plain XML nodes/edges/connections into ``workdir`` and run netconvert; returns the .net.xml path."""
    workdir = Path(workdir)
    nodes, edges, conns = [], [], []
    for j in range(spec.n_junctions):
        n, e, c = junction_xml(j, *copy_centre(j, spec.n_junctions, spec.copy_spacing), spec)
        nodes += n
        edges += e
        conns += c
    files = {"ducf.nod.xml": ("nodes", nodes), "ducf.edg.xml": ("edges", edges), "ducf.con.xml": ("connections", conns)}
    for name, (tag, lines) in files.items():
        (workdir / name).write_text(f"<{tag}>\n" + "\n".join(lines) + f"\n</{tag}>\n")
    net = workdir / "ducf.net.xml"
    cmd = [
        sumo_tool("netconvert"),
        "--node-files", str(workdir / "ducf.nod.xml"),
        "--edge-files", str(workdir / "ducf.edg.xml"),
        "--connection-files", str(workdir / "ducf.con.xml"),
        "--no-turnarounds", "true",
        "--offset.disable-normalization", "true",
        "--output-file", str(net),
    ]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return net


def routes_xml(vtype: dict[str, str], n_junctions: int = 1) -> list[str]:
    """The vehicle type and one route per (copy, lane); vehicles are added to them later (file or libsumo)."""
    attrs = " ".join(f'{k}="{v}"' for k, v in vtype.items())
    lines = [f"  <vType {attrs}/>"]
    for j in range(n_junctions):
        for lane in range(len(APPROACHES)):
            lines.append(f'  <route id="{route_id(j, lane)}" edges="{approach_edge(j, lane)} {exit_edge(j, lane)}"/>')
    return lines
