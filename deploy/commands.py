"""`ducf up`, `ducf router` and `ducf status`: the deployment-side commands."""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.runtime import ConfigOpt, ConnectOpt, LogJsonOpt, LogLevelOpt, SetOpt, daemon_config, event, fail, setup_logging
from common.stats import DaemonStats, UpSummary, VehicleStats, parse_stats
from deploy.launcher import DEFAULT_INTERSECTIONS, DEFAULT_MAX_RESTARTS

log = logging.getLogger("ducf.deploy")
# the launcher's default fleet, spelled as the --intersections option takes it
DEFAULT_INTERSECTIONS_TEXT = ",".join(f"{x}={d:g}" for x, d in DEFAULT_INTERSECTIONS)


def parse_intersections(text: str) -> list[tuple[str, float]]:
    """'A=300,B=900' → [('A', 300.0), ('B', 900.0)]."""
    from common.keys import check_id

    out = []
    for item in filter(None, (t.strip() for t in text.split(","))):
        name, _, density = item.partition("=")
        try:
            out.append((check_id(name.strip(), "intersection id"), float(density)))
        except ValueError as exc:
            fail(f"--intersections item {item!r}: {exc}")
        if not out[-1][1] > 0:
            fail(f"--intersections item {item!r}: density must be > 0")
    if not out or len({x for x, _ in out}) != len(out):
        fail("--intersections needs one or more distinct NAME=DENSITY items")
    return out


def up(
    intersections: Annotated[str, typer.Option(help="NAME=DENSITY,… (veh/lane/hour)")] = DEFAULT_INTERSECTIONS_TEXT,
    rounds: Annotated[Optional[int], typer.Option(help="federated rounds (federation.rounds)")] = None,
    out: Annotated[Path, typer.Option(help="run directory: logs, stats, stores, checkpoints, summary.json")] = Path("runs/up"),
    resume: Annotated[bool, typer.Option(help="keep the stores and checkpoints already in --out")] = False,
    port: Annotated[Optional[int], typer.Option(help="router port on 127.0.0.1 (edge-cloud: the cloud router's; default: a free one)")] = None,
    topology: Annotated[str, typer.Option(
        help="single: one router; edge-cloud: a router per intersection site, meshed with a cloud router (each link's bytes counted)")
    ] = "single",
    evaluate_seconds: Annotated[float, typer.Option(help="simulated seconds per density to evaluate the final model (0: skip)")] = 120.0,
    max_restarts: Annotated[int, typer.Option(
        min=0, help="restarts per tier after it dies, with backoff 0.5, 1, 2 … 8 s (0: the first death stops the run)")
    ] = DEFAULT_MAX_RESTARTS,
    signing: Annotated[bool, typer.Option(
        help="a key set for the run (in --out/keys): rounds, models and updates signed and verified")] = True,
    dashboard: Annotated[bool, typer.Option(help="serve the run's live page (`ducf dashboard`) on 127.0.0.1 (pip install 'ducf[dashboard]')")] = False,
    dashboard_port: Annotated[int, typer.Option(min=1, max=65535, help="the live page's port (with --dashboard)")] = 8050,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Start embedded routers, the aggregator and every intersection's trainer and vehicles; train; summarize."""
    from deploy.launcher import run_up
    from deploy.topology import TOPOLOGIES

    setup_logging(log_json, log_level)
    if topology not in TOPOLOGIES:
        fail(f"--topology must be one of {', '.join(TOPOLOGIES)}, got {topology!r}")
    sets = list(set_ or []) + ([f"federation.rounds={rounds}"] if rounds is not None else [])
    daemon_config(config, sets, None)  # validate before anything starts
    import signal

    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops the run like Ctrl-C: tiers first
    if dashboard:
        from deploy.cli import COMMANDS

        missing = COMMANDS["dashboard"].missing()
        if missing:
            fail(f"--dashboard needs {', '.join(missing)}, which this installation lacks (pip install 'ducf[dashboard]')")
        typer.echo(f"dashboard: http://127.0.0.1:{dashboard_port}/", err=True)
    try:
        summary = run_up(parse_intersections(intersections), out, sets, config, port, resume, evaluate_seconds, progress=True,
                         max_restarts=max_restarts, topology=topology, signing=signing,
                         dashboard_port=dashboard_port if dashboard else None)
    except KeyboardInterrupt:
        typer.echo("ducf up: interrupted; every tier was stopped", err=True)
        raise typer.Exit(130) from None
    print_summary(summary, out)
    code = summary["exit_codes"].get("aggregator")
    if code or summary.get("gave_up"):  # a signal (negative) or a tier that gave up: still a failure
        raise typer.Exit(code if code and code > 0 else 1)


def print_summary(summary: dict, out: Path) -> None:
    """The tables of a `ducf up` summary (summary.json's content; a summary of another version prints what it shares)."""
    from rich.console import Console
    from rich.table import Table

    from deploy.launcher import describe_exit

    s = UpSummary.model_validate(summary)
    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else 150)
    rounds = s.rounds_completed if "rounds_completed" in s.model_fields_set else len(s.rounds)
    t = Table(title=f"ducf up: {rounds} rounds, {s.strategy}, p={s.discard_factor}, {s.wall_s} s")
    for col in ("intersection", "density", "generated", "uploaded", "saving", "stored", "loss first→last", "collided", "v_mean", "disc/step",
                "model-driven", "take-overs"):
        t.add_column(col, justify="right")
    for x, i in s.intersections.items():
        losses, last, shield = i.train_loss, (i.driving[-1] if i.driving else None), i.shield
        driven = shield.model_driven_steps
        t.add_row(x, f"{i.density:g}", str(i.generated), str(i.uploaded), f"{i.communication_saving:.2%}", str(i.stored),
                  f"{losses[0][1]:.4f}→{losses[-1][1]:.4f}" if losses else "-", str(sum(r.collided for r in i.driving)),
                  f"{last.mean_velocity if last else 0:.2f}", f"{last.discomfort_per_step if last else 0:.2f}",
                  f"{driven / shield.vehicle_steps:.0%}" if shield.vehicle_steps else "-",
                  f"{shield.take_overs / driven:.1%}" if driven else "-")
    console.print(t)
    tiers = Table(title="tiers" + (f" (gave up: {s.gave_up})" if s.gave_up else ""))
    for col in ("tier", "restarts", "exits before", "final", "stats lost"):
        tiers.add_column(col, justify="right")
    for name, r in s.tiers.items():
        tiers.add_row(name, str(r.restarts), ", ".join(describe_exit(c) for c in r.exits) or "-", describe_exit(r.final), str(r.stats_missing))
    console.print(tiers)
    refused = [(source, label, n) for source, counts in s.refusals.items() for label, n in counts.items() if n]
    if refused:
        refusals = Table(title="refusals (messages dropped as invalid or out of bounds)")
        for col in ("tier", "kind:reason", "count"):
            refusals.add_column(col, justify="right")
        for row in refused:
            refusals.add_row(row[0], row[1], str(row[2]))
        console.print(refusals)
    links = Table(title="traffic per link (seen by the router" + ("s" if s.topology == "edge-cloud" else "") + ")")
    for col in ("link", "messages", "bytes"):
        links.add_column(col, justify="right")
    for link, v in s.links.items():
        links.add_row(link, str(v.messages), str(v.bytes))
    console.print(links)
    if s.topology == "edge-cloud":
        print_edge_cloud(console, s)
    if s.evaluation:
        ev = Table(title="final global model, evaluated")
        for col in ("density", "mode", "vehicles", "collided", "v_mean", "disc/step", "disc_sum"):
            ev.add_column(col, justify="right")
        for r in s.evaluation:
            ev.add_row(f"{r['density']:g}", r["mode"], str(r["vehicles"]), str(r["collided"]), f"{r['mean_velocity']:.2f}",
                       f"{r['discomfort_per_step']:.2f}", f"{r['discomfort_sum']:.1f}")
        console.print(ev)
    console.print(f"summary: {out / 'summary.json'}")


def print_edge_cloud(console, summary: UpSummary) -> None:
    """The edge-cloud tables: what each router's watcher saw per link, and each site↔cloud TCP link's bytes."""
    from rich.table import Table

    routers = Table(title="traffic per router and link (each router's watcher: a site's own keys, the cloud's ducf/cloud/**)")
    for col in ("router", "link", "messages", "bytes"):
        routers.add_column(col, justify="right")
    for name, r in summary.routers.items():
        for link, v in r.links.items():
            routers.add_row(name, link, str(v.messages), str(v.bytes))
    console.print(routers)
    sites = Table(title="site <-> cloud links (bytes on each site router's TCP connection to the cloud router)")
    for col in ("site", "site->cloud", "cloud->site", "VI->ET at the edge", "ET->CA at the cloud", "site->cloud / VI->ET"):
        sites.add_column(col, justify="right")
    for x, e in summary.edge_cloud.items():
        share = e.site_to_cloud_per_experience_byte
        sites.add_row(x, str(e.site_to_cloud_bytes), str(e.cloud_to_site_bytes), str(e.experience_bytes_at_edge),
                      str(e.update_bytes_at_cloud), "-" if share is None else f"{share:.2%}")
    console.print(sites)


def eval_(
    model: Annotated[Path, typer.Option(help="a model file (e.g. runs/up/global_model.ducf)")],
    densities: Annotated[str, typer.Option(help="veh/lane/hour, comma-separated")] = "300,900,1500,2100",
    modes: Annotated[str, typer.Option(help="driving modes, comma-separated: rule, model, model+rule")] = "rule,model+rule,model",
    seeds: Annotated[int, typer.Option(help="held-out seeds per density (101, 102, …; no training run uses them)")] = 3,
    seconds: Annotated[float, typer.Option(help="simulated seconds per seed")] = 120.0,
    backend: Annotated[str, typer.Option(help="ducf (DUCF's world) | sumo (vehicles move in SUMO: pip install 'ducf[sumo]')")] = "ducf",
    as_json: Annotated[bool, typer.Option("--json", help="print JSON rows")] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """Evaluate a model file: collisions, velocity and discomfort per density and mode, on held-out seeds."""
    from common.codec import CodecError
    from common.model_file import read_model_message
    from vehicle_interactor import EVAL_MODES, check_backend, evaluate

    setup_logging(False, "WARNING")
    cfg = daemon_config(config, set_, None)
    try:
        message = read_model_message(model)
        weights = message.weights
        # the file says which state its model reads: evaluate it on that one
        cfg = cfg.model_copy(update={"state": cfg.state.model_copy(update={"features": message.state_features})})
    except OSError as exc:
        fail(f"cannot read --model {model}: {exc.strerror or exc}")
    except CodecError as exc:
        fail(f"--model {model} is not a DUCF model file: {exc}")
    try:
        wanted = [float(d) for d in densities.split(",") if d.strip()]
    except ValueError:
        fail(f"--densities must be numbers separated by commas, got {densities!r}")
    chosen = tuple(m.strip() for m in modes.split(",") if m.strip())
    if not wanted or any(d <= 0 for d in wanted):
        fail(f"--densities must be positive veh/lane/hour, got {densities!r}")
    if not chosen or any(m not in EVAL_MODES for m in chosen):
        fail(f"--modes must be among {', '.join(EVAL_MODES)}, got {modes!r}")
    if seeds < 1 or not seconds > 0:
        fail("--seeds must be ≥ 1 and --seconds > 0")
    check_backend(backend)
    try:
        rows = evaluate(cfg, weights, wanted, seconds, seeds, chosen, backend=backend)
    except ValueError as exc:  # weights of another shape than the configured policy
        fail(f"--model {model}: {exc}")
    if as_json:
        typer.echo(json.dumps(rows))
        return
    for r in rows:
        typer.echo(f"density={r['density']:g} mode={r['mode']} vehicles={r['vehicles']} collided={r['collided']} "
                   f"collision_ratio={r['collision_ratio']:.4f} mean_velocity={r['mean_velocity']:.2f} "
                   f"discomfort_per_step={r['discomfort_per_step']:.3f}")


def router(
    listen: Annotated[Optional[list[str]], typer.Option(help="endpoint(s) to listen on")] = None,
    zenoh_config: Annotated[Optional[Path], typer.Option(help="a zenohd-style JSON5 config file")] = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """A stand-alone Zenoh router (a Python session in router mode), until SIGINT/SIGTERM."""
    import zenoh

    from common.runtime import StopFlag
    from common.zenoh_session import router_config

    setup_logging(log_json, log_level)
    endpoints = list(listen or ["tcp/127.0.0.1:7447"])
    if zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(zenoh_config))
        except Exception as exc:
            fail(f"cannot read --zenoh-config {zenoh_config}: {exc}")
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(endpoints))
    else:
        conf = router_config(endpoints)
    stop = StopFlag()
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        fail(f"router could not start on {endpoints}: {exc}", code=3)
    event(log, "router_started", listen=endpoints, config=str(zenoh_config) if zenoh_config else None)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
        event(log, "router_stopped", signal=stop.signal)


def _node_stats(session, role: str, node: str, timeout_s: float) -> DaemonStats | None:
    """A live daemon's counters from its stats queryable; None if it did not answer (or answered what fits no
    stats model)."""
    from common import keys
    from common.zenoh_session import get_latest

    try:
        payload = get_latest(session, keys.stats(role, node), timeout_s=timeout_s)
    except ValueError:  # a node id that is not a valid key segment
        return None
    if payload is None or len(payload) > 1 << 20:
        return None
    try:
        return parse_stats(json.loads(payload))
    except ValueError:
        return None


def _driving(stats: DaemonStats | None) -> dict:
    """Which model a vehicle drives (or a trainer holds): global version, source and mode, where reported."""
    if stats is None:
        return {}
    reported = stats.model_dump(include={"global_version", "model_source", "mode"}, exclude_unset=True)
    return {k: v for k, v in reported.items() if isinstance(v, (int, str))}


def status(
    connect: ConnectOpt = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for the router and for replies")] = 3.0,
    expect: Annotated[Optional[list[str]], typer.Option(help="ROLE/ID that must be alive (exit 1 if not)")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print JSON")] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
) -> None:
    """List the live DUCF nodes (liveliness) with role, intersection, model version, round and refused messages."""
    import zenoh

    from common import keys
    from common.codec import decode
    from common.messages import EdgeModel, GlobalModel
    from common.zenoh_session import get_latest, make_config

    setup_logging(False, "WARNING")
    cfg = daemon_config(config, set_, connect)
    try:
        session = zenoh.open(make_config(cfg.zenoh, connect_timeout_s=timeout))
    except Exception as exc:
        fail(f"no router at {list(cfg.zenoh.connect)}: {exc}", code=3)
    with session:
        nodes = []
        for reply in session.liveliness().get(keys.ALIVE_ALL, timeout=timeout):
            if reply.ok is not None:
                try:
                    nodes.append(keys.parse_alive_key(reply.ok.key_expr))
                except ValueError:  # a token that is not a DUCF node's: not listed
                    continue
        rows = []
        for role, node in sorted(set(nodes)):
            row = {"role": role, "id": node, "intersection": node if role in (keys.ROLE_VI, keys.ROLE_ET) else None,
                   "model_version": None, "round": None}
            key = keys.cloud_model() if role == keys.ROLE_CA else keys.edge_model(node) if role == keys.ROLE_ET else None
            payload = get_latest(session, key, timeout_s=min(timeout, 1.0)) if key else None
            if payload is not None:
                try:
                    msg = decode(payload, (GlobalModel, EdgeModel))
                    row["model_version"] = msg.version
                    row["round"] = getattr(msg, "round", None)
                except ValueError:
                    pass
            stats = _node_stats(session, role, node, min(timeout, 1.0))
            if isinstance(stats, VehicleStats) and "model_version" in stats.model_fields_set:
                row["model_version"] = stats.model_version
            row.update(_driving(stats))
            row["refused"] = None if stats is None else stats.rejected
            rows.append(row)
    if as_json:
        typer.echo(json.dumps(rows))
    else:
        for r in rows:
            refused = r["refused"]
            top = ", ".join(f"{k}={v}" for k, v in sorted(refused.items(), key=lambda kv: -kv[1])[:3]) if refused else ""
            driving = "".join(f" {k}={r[k]}" for k in ("global_version", "model_source", "mode") if k in r)
            typer.echo(f"{r['role']:<11} {r['id']:<8} model_version={r['model_version']} round={r['round']}{driving} "
                       f"refused={sum(refused.values()) if refused is not None else '?'}" + (f" ({top})" if top else ""))
        if not rows:
            typer.echo("no live DUCF nodes")
    missing = [e for e in expect or [] if tuple(e.split("/", 1)) not in {(r["role"], r["id"]) for r in rows}]
    if missing:
        typer.echo(f"not alive: {', '.join(missing)}", err=True)
        raise typer.Exit(1)
