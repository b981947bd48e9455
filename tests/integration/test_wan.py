"""Sites on their own networks behind a WAN that misbehaves, on a real Docker engine.

The compose deployment with deploy/docker-compose.wan.yml (Toxiproxy on every uplink), as deploy/README
gives it: no vehicle interactor or trainer container can open a connection to the cloud router (nor to
anything of the cloud); site D is cut off from the cloud for 60 s in mid-training and healed through
Toxiproxy's HTTP API (deploy/wan.py). Meanwhile site D keeps driving and storing experience; after the
heal every round completes once, site D is back in the last rounds, and none of its experience was
lost (what its vehicles uploaded, its trainer stored). Traffic is read on the containers' interfaces.
"""

from __future__ import annotations

import json
import time

import pytest

from deploy.compose_driver import Deployment, compose_env, connection_probe, reached, wait_for
from deploy.wan import toxiproxy_of, uplink

FILES = ["-f", "deploy/docker-compose.yml", "-f", "deploy/docker-compose.wan.yml"]
SITES = {"A": 300, "B": 900, "C": 1500, "D": 2100}
ROUNDS = 24  # 5-8 s each: the cut (60 s) covers up to a dozen, and several rounds after the heal remain
REJOIN_S = 2.0  # after trainer-D sees the aggregator again, the aggregator sees trainer-D: the same link
DEADLINE_S = 30.0
CUT_S = 60.0
UP_TIMEOUT_S = 1500

pytestmark = [pytest.mark.docker, pytest.mark.integration]


@pytest.fixture(scope="module")
def wan(docker_engine, tmp_path_factory):
    d = Deployment(FILES, compose_env(tmp_path_factory.mktemp("wan"), f"[federation]\nrounds = {ROUNDS}\nround_deadline_s = {DEADLINE_S}\n",
                                      "ducfwan"))
    d.compose("up", "-d", "--build", "--wait", "--wait-timeout", "600", timeout=UP_TIMEOUT_S)
    yield d
    d.compose("down", "-v", "--remove-orphans", timeout=300, check=False)


def can_connect(d: Deployment, service: str, targets: list[tuple[str, int]]) -> list[tuple[str, int]]:
    """The (host, port) targets a service's container can open a TCP connection to."""
    return reached(d.compose("exec", "-T", service, "python", "-c", connection_probe(targets), timeout=120).stdout)


def test_every_service_is_healthy_and_only_the_cloud_router_is_published_on_loopback(wan):
    states = wan.states()
    assert len(states) == 15, sorted(states)
    assert all(row.get("Health") == "healthy" for row in states.values()), {s: row.get("Health") for s, row in states.items()}
    for service in states:
        ports = wan.inspect(service, "{{json .NetworkSettings.Ports}}")
        bound = [b for b in json.loads(ports).values() if b]
        if service == "zenohd":
            assert all(b["HostIp"] == "127.0.0.1" for binding in bound for b in binding), bound
        else:
            assert bound == [], (service, bound)


def test_a_site_cut_off_for_60_s_drives_on_rejoins_and_loses_no_experience(wan):
    api = toxiproxy_of(wan.project)
    wait_for(lambda: (wan.health_file("aggregator") or {}).get("next_round", 0) >= 1, 300, "round 0")
    before = {"uplink": wan.bytes_by_network("zenohd-D")["uplink-D"], "added": wan.total_added("D"),
              "clock": wan.health_file("vehicle-D")["sim_clock"]}
    cut_in_round = wan.health_file("aggregator")["next_round"]
    api.set_enabled(uplink("D"), False)
    cut_at = time.monotonic()
    try:
        trainer = wait_for(lambda: (lambda st: st if st and not st["cloud_reachable"] else None)(wan.health_file("trainer-D")), 30,
                           "trainer-D to see the cloud gone")
        time.sleep(max(0.0, CUT_S / 2 - (time.monotonic() - cut_at)))
        mid = {"uplink": wan.bytes_by_network("zenohd-D")["uplink-D"], "added": wan.total_added("D"),
               "clock": wan.health_file("vehicle-D")["sim_clock"]}
        time.sleep(max(0.0, CUT_S - (time.monotonic() - cut_at)))
        during = {"added": wan.total_added("D"), "clock": wan.health_file("vehicle-D")["sim_clock"],
                  "trainer": wan.health_file("trainer-D"), "aggregator": wan.health_file("aggregator")}
    finally:
        api.set_enabled(uplink("D"), True)
    healed_at = time.time()
    back_at = wait_for(lambda: (lambda st: time.time() if st and st["cloud_reachable"] else None)(wan.health_file("trainer-D")), 60,
                       "trainer-D to see the cloud again", poll_s=0.5)
    print(f"cut in round {cut_in_round}; before {before}; mid {mid}; at the heal: clock {during['clock']}, added {during['added']}")
    # cut off, site D drove on (on its last model) and stored its experience
    assert during["clock"] > mid["clock"] > before["clock"], "site D's vehicles stopped driving while cut off"
    assert during["added"] > mid["added"] > before["added"], "site D's trainer stopped storing experience while cut off"
    assert during["trainer"]["cut_off_sim_s"] > 0
    assert during["aggregator"]["next_round"] > cut_in_round, "the other sites' rounds stopped while D was cut off"
    # rounds during the cut went on without D (at the deadline for the round that expected it)
    cut_rounds = [r for r in during["aggregator"]["rounds"] if r["round"] > cut_in_round]
    assert cut_rounds and all("D" not in r["intersections"] for r in cut_rounds), cut_rounds

    wait_for(lambda: wan.health_file("aggregator")["next_round"] >= ROUNDS, 900, f"all {ROUNDS} rounds")
    agg = wan.health_file("aggregator")
    rounds = [r["round"] for r in agg["rounds"]]
    assert rounds == list(range(ROUNDS)), f"a round was counted twice or skipped: {rounds}"
    # the healed site is in every round started once it is back (its token seen again), and no round waits for it
    print(f"healed at {healed_at:.3f}, trainer-D saw the cloud again {back_at - healed_at:.1f} s later; rounds "
          f"{[(r['round'], round(r['started_at'] - healed_at, 1), r['seconds'], sorted(r['intersections'])) for r in agg['rounds']]}")
    after_heal = [r for r in agg["rounds"] if r["started_at"] > back_at + REJOIN_S]
    assert len(after_heal) >= 2, f"{len(after_heal)} rounds after site D was back: raise ROUNDS"
    assert all("D" in r["intersections"] and r["seconds"] < DEADLINE_S for r in after_heal), after_heal
    # no experience lost at the site: what D's vehicles uploaded, D's trainer stored (its vehicles wait for the
    # next round now, so the counts stand still)
    time.sleep(3)
    trainer = wan.health_file("trainer-D")
    refused = sum(n for k, n in trainer["rejected"].items() if k.startswith("experience"))
    assert trainer["vehicle_counts"]["uploaded"] == trainer["received"] + refused, trainer
    assert refused == 0, trainer["rejected"]
    assert trainer["received"] > 0 and trainer["cloud_reachable"]
    print(f"rounds {[(r['round'], r['seconds'], sorted(r['intersections'])) for r in agg['rounds']]}; trainer-D resent "
          f"{trainer['updates_resent']} updates; uploaded {trainer['vehicle_counts']['uploaded']} = received {trainer['received']}")


def test_no_vehicle_or_trainer_container_can_reach_the_cloud(wan):
    cloud_router = [wan.address("zenohd", "cloud")]
    proxy = list(wan.networks("wan").values())
    aggregator = [wan.address("aggregator", "cloud")]
    targets = ([("zenohd", 7447), ("wan", 8474)] + [(a, 7447) for a in cloud_router + aggregator]
               + [(p["IPAddress"], port) for p in proxy for port in (8474, 17441, 17442, 17443, 17444)])
    for x in SITES:
        site_router = wan.address(f"zenohd-{x}", f"site-{x}")
        for service in (f"vehicle-{x}", f"trainer-{x}"):
            assert can_connect(wan, service, targets + [(site_router, 7447)]) == [(site_router, 7447)], service
    # and the cloud cannot open a connection into a site
    sites = [(wan.address(f"trainer-{x}", f"site-{x}"), 1) for x in SITES] + [(wan.address(f"zenohd-{x}", f"site-{x}"), 7447) for x in SITES]
    assert can_connect(wan, "aggregator", sites + [("zenohd", 7447)]) == [("zenohd", 7447)]
