"""The compose deployment behind a WAN that misbehaves: one fresh deployment per scenario, measured.

    python benchmarks/bench_wan.py --json docs/measurements/wan.json   # every scenario (the README's table)
    python benchmarks/bench_wan.py --quick                              # plain and a 20 s cut, 3 rounds each

Each scenario starts `docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.wan.yml up`
under its own project name, lets round 0 complete, applies its fault through Toxiproxy's API or the
engine (deploy/wan.py), waits for the run's last round and for the sites to settle, and reads:
rounds completed and wall time per round (from the fault to the last round), bytes over each site's
uplink and at each site (on the site router's interfaces: its uplink-X and site-X networks), experience
lost (what each site's vehicles uploaded less what its trainer stored or refused: must be 0),
refusals, updates resent after a cut, and the final global model's driving on held-out seeds (fetched
from the cloud router on 127.0.0.1:7447, driven alone in DUCF's world). It takes each deployment down
with its volumes; a deployment of yours under another project name is left alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.compose_driver import Deployment, compose_env, docker_available, wait_for  # noqa: E402
from deploy.wan import toxiproxy_of, uplink  # noqa: E402

FILES = ["-f", "deploy/docker-compose.yml", "-f", "deploy/docker-compose.wan.yml"]
SITES = ("A", "B", "C", "D")
DENSITIES = {"A": 300, "B": 900, "C": 1500, "D": 2100}


def all_uplinks(action):
    def apply(d: Deployment, api) -> None:
        for x in SITES:
            action(api, uplink(x))
    return apply


def cut_site(seconds: float, site: str = "D"):
    def apply(d: Deployment, api) -> None:
        api.set_enabled(uplink(site), False)
        time.sleep(seconds)
        api.set_enabled(uplink(site), True)
    return apply


def restart(service: str):
    """Restart a router; its interface counters start again at 0, so what they held is kept aside."""
    def apply(d: Deployment, api) -> dict:
        held = site_bytes(d)
        d.compose("restart", service, timeout=120)
        return {x: v for x, v in held.items() if service == f"zenohd-{x}"}
    return apply


# a cut needs rounds after it: the run goes on without the site for as long as the cut lasts
EXTRA_ROUNDS = {"site D cut off 60 s": 10, "site D cut off 20 s": 3}
SCENARIOS = {
    "plain": lambda d, api: None,
    "latency 50 ms ± 5 ms": all_uplinks(lambda api, p: api.latency(p, 50, 10)),
    "latency 200 ms ± 20 ms": all_uplinks(lambda api, p: api.latency(p, 200, 40)),
    "uplinks at 1 Mbit/s": all_uplinks(lambda api, p: api.bandwidth(p, 125)),
    "site D cut off 60 s": cut_site(60.0),
    "cloud router restarted": restart("zenohd"),
    "site D's router restarted": restart("zenohd-D"),
}
QUICK = {"plain": SCENARIOS["plain"], "site D cut off 20 s": cut_site(20.0)}


def site_bytes(d: Deployment) -> dict[str, dict[str, int]]:
    out = {}
    for x in SITES:
        nets = d.bytes_by_network(f"zenohd-{x}")
        out[x] = {"uplink": sum(nets[f"uplink-{x}"]), "site": sum(nets[f"site-{x}"])}
    return out


def fetch_global_model(out: Path) -> Path:
    """The aggregator's newest global model, from the host through the published cloud router."""
    from common import keys
    from common.codec import decode
    from common.config import ZenohParams
    from common.messages import GlobalModel
    from common.model_file import write_model_file
    from common.zenoh_session import get_latest, open_session

    with open_session(ZenohParams(connect=("tcp/127.0.0.1:7447",)), connect_timeout_s=10.0) as session:
        payload = get_latest(session, keys.cloud_model(), timeout_s=10.0)
    if payload is None:
        raise RuntimeError("no global model from the cloud router")
    return write_model_file(out, decode(payload, GlobalModel))


def driving(model: Path, seconds: float, seeds: int) -> dict:
    from common.config import load_config
    from common.model_file import read_model_file
    from vehicle_interactor import evaluate

    rows = evaluate(load_config(None, {}), read_model_file(model), list(DENSITIES.values()), seconds, seeds, ("model",))
    vehicles = sum(r["vehicles"] for r in rows)
    return {"model_alone_collided": sum(r["collided"] for r in rows), "vehicles": vehicles,
            "mean_velocity": round(sum(r["mean_velocity"] * r["vehicles"] for r in rows) / max(vehicles, 1), 3)}


def run_scenario(name: str, fault, rounds: int, deadline_s: float, eval_s: float, eval_seeds: int, tmp: Path) -> dict:
    rounds += EXTRA_ROUNDS.get(name, 0)
    d = Deployment(FILES, compose_env(tmp, f"[federation]\nrounds = {rounds}\nround_deadline_s = {deadline_s}\n", "ducfbenchwan"))
    try:
        d.compose("up", "-d", "--build", "--wait", "--wait-timeout", "600", timeout=1800)
        agg = lambda: d.health_file("aggregator") or {}  # noqa: E731
        wait_for(lambda: agg().get("next_round", 0) >= 1, 600, "round 0")
        start_round, started = agg()["next_round"], time.monotonic()
        before = site_bytes(d)
        held = fault(d, toxiproxy_of(d.project)) or {}  # counters of a restarted router, up to its restart
        wait_for(lambda: agg().get("next_round", 0) >= rounds, 1800, f"{rounds} rounds", poll_s=1.0)
        wall = time.monotonic() - started
        after = site_bytes(d)
        for x, counts in held.items():
            after[x] = {k: after[x][k] + counts[k] for k in counts}
        time.sleep(4)  # the sites settle: vehicles wait for a round that will not come
        final = agg()
        trainers = {x: d.health_file(f"trainer-{x}") for x in SITES}
        lost, refusals = {}, sum(final["rejected"].values())
        for x, t in trainers.items():
            refused = sum(n for k, n in t["rejected"].items() if k.startswith("experience"))
            lost[x] = t["vehicle_counts"]["uploaded"] - t["received"] - refused
            refusals += sum(t["rejected"].values())
        model = driving(fetch_global_model(tmp / f"{uuid.uuid4().hex[:6]}.ducf"), eval_s, eval_seeds)
        rows = final["rounds"]
        return {
            "scenario": name, "rounds_completed": final["next_round"], "rounds_unique": len({r["round"] for r in rows}) == len(rows),
            "wall_s_per_round": round(wall / max(final["next_round"] - start_round, 1), 2),
            "sites_per_round": [len(r["intersections"]) for r in rows],
            "uplink_bytes": {x: after[x]["uplink"] - before[x]["uplink"] for x in SITES},
            "site_bytes": {x: after[x]["site"] - before[x]["site"] for x in SITES},
            "experience_lost": lost, "refusals": refusals,
            "updates_resent": {x: t["updates_resent"] for x, t in trainers.items()},
            "cut_off_sim_s": {x: t["cut_off_sim_s"] for x, t in trainers.items()},
            "final_model": model,
        }
    finally:
        d.compose("down", "-v", "--remove-orphans", timeout=300, check=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="two scenarios (plain, a 20 s cut), 3 rounds each")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--deadline", type=float, default=30.0, help="federation.round_deadline_s")
    ap.add_argument("--only", action="append", help="run this scenario (repeatable); with --json, its entries in the file "
                                                    "are replaced and the others kept")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    problem = docker_available()
    if problem:
        sys.exit(f"no Docker engine: {problem}")
    scenarios = QUICK if args.quick else SCENARIOS
    if args.only:
        scenarios = {name: {**SCENARIOS, **QUICK}[name] for name in args.only}
    rounds, eval_s, eval_seeds = (3, 30.0, 1) if args.quick else (args.rounds, 60.0, 2)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, fault in scenarios.items():
            r = run_scenario(name, fault, rounds, args.deadline, eval_s, eval_seeds, Path(tmp))
            results.append(r)
            print(json.dumps(r), flush=True)
    if args.only and args.json and args.json.exists():  # the other scenarios' entries stay, in their order
        kept = {r["scenario"]: r for r in json.loads(args.json.read_text())["scenarios"]}
        kept.update({r["scenario"]: r for r in results})
        results = list(kept.values())
    print(f"\n{'scenario':28} rounds  s/round  uplink kB (A B C D)          site MB (A B C D)        lost  refused  model alone")
    for r in results:
        up = " ".join(f"{r['uplink_bytes'][x] / 1e3:6.0f}" for x in SITES)
        site = " ".join(f"{r['site_bytes'][x] / 1e6:5.1f}" for x in SITES)
        m = r["final_model"]
        print(f"{r['scenario']:28} {r['rounds_completed']:6d} {r['wall_s_per_round']:8.1f}  {up}   {site}   "
              f"{sum(r['experience_lost'].values()):4d} {r['refusals']:8d}  {m['model_alone_collided']}/{m['vehicles']} "
              f"at {m['mean_velocity']:.2f} m/s")
    if args.json:
        args.json.write_text(json.dumps({"rounds": rounds, "round_deadline_s": args.deadline, "eval_seconds": eval_s,
                                         "eval_seeds": eval_seeds, "scenarios": results}, indent=1) + "\n")


if __name__ == "__main__":
    main()
