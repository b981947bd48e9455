"""The stats models of common/stats.py fit what the daemons report: each role's ``stats()`` (fresh, and
after a few federated rounds on the in-memory bus, with rounds, updates and episodes recorded) parses
as its model, declares every key it reports and dumps back to the same JSON; a ``?fields=`` reply and
stats of an unknown role or with unknown keys parse too; and the `ducf up` summary built from merged
stats round-trips through summary.json."""

from __future__ import annotations

import io
import json
import time
from contextlib import redirect_stdout

import pytest

from cloud_aggregator.daemon import CloudAggregator
from common.config import load_config
from common.runtime import StopFlag
from common.stats import (STATS_BY_ROLE, AggregatorStats, DaemonStats, TrainerStats, UpSummary, VehicleStats, parse_stats)
from deploy.launcher import by_round, completed_rounds, intersection_summary, merge_incarnations
from edge_trainer.daemon import EdgeTrainer
from tests.unit.fakes import FakeSession
from tests.unit.test_federation_in_memory import SITES, Federation, config
from vehicle_interactor.daemon import VehicleInteractor

MODELS = {"aggregator": AggregatorStats, "trainer": TrainerStats, "vehicle": VehicleStats}


def as_json(stats: dict) -> dict:
    """What travels: the stats queryable and the stats file write them with json.dumps(default=str)."""
    return json.loads(json.dumps(stats, default=str))


def check_fits(stats: dict) -> None:
    sent = as_json(stats)
    parsed = parse_stats(sent)
    model = MODELS[sent["role"]]
    assert type(parsed) is model
    assert set(sent) <= set(model.model_fields), f"keys {model.__name__} does not declare: {set(sent) - set(model.model_fields)}"
    assert parsed.model_dump(mode="json", exclude_unset=True) == sent  # nothing lost, nothing added


def test_every_role_has_a_model():
    assert STATS_BY_ROLE == MODELS


def test_fresh_daemons_stats_fit_their_models(tmp_path):
    cfg = load_config(None, [f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}"])
    stop = StopFlag(install=False)
    trainer = EdgeTrainer(cfg, FakeSession(), "A", 300.0, stop)
    try:
        for daemon in (CloudAggregator(cfg, FakeSession(), stop), trainer, VehicleInteractor(cfg, FakeSession(), "A", 300.0, stop)):
            check_fits(daemon.stats())
    finally:
        trainer.store.close()


@pytest.fixture(scope="module")
def federation(tmp_path_factory):
    fed = Federation(config(tmp_path_factory.mktemp("stats")))
    try:
        fed.threads[0].join(120)  # the aggregator returns after its last round
        assert not fed.threads[0].is_alive(), "the aggregator did not finish its rounds in 120 s"
        time.sleep(0.3)
    finally:
        fed.stop()
    assert not fed.errors, fed.errors
    return fed


def test_stats_after_federated_rounds_fit_their_models(federation):
    aggregator, trainer = federation.aggregator.stats(), federation.trainers["A"].stats()
    assert aggregator["rounds"] and trainer["updates"]  # the records are there to be checked
    for stats in (aggregator, trainer, *(v.stats() for v in federation.vehicles.values())):
        check_fits(stats)
    # the stats file adds the process's peak memory, the health file its pid and start
    check_fits({**trainer, "peak_rss_mb": 512.5})
    assert parse_stats(as_json({**aggregator, "pid": 7, "started_at": 1.5})).model_extra == {"pid": 7, "started_at": 1.5}


def test_a_fields_reply_parses_with_only_what_was_asked(federation):
    stats = federation.vehicles["A"].stats()
    reply = {k: stats[k] for k in ("role", "intersection", "rejected", "model_version")}
    parsed = parse_stats(as_json(reply))
    assert isinstance(parsed, VehicleStats) and parsed.model_fields_set == set(reply)
    assert parsed.generated == 0 and parsed.model_version == stats["model_version"]


def test_stats_of_an_unknown_role_or_with_new_keys_parse_and_wrong_types_do_not():
    other = parse_stats({"role": "relay", "rejected": {"x:y": 2}, "forwarded": 10})
    assert type(other) is DaemonStats and other.rejected == {"x:y": 2} and other.model_extra == {"forwarded": 10}
    newer = parse_stats({"role": "trainer", "received": 3, "received_by_vehicle": {"v1": 3}})
    assert isinstance(newer, TrainerStats) and newer.model_extra == {"received_by_vehicle": {"v1": 3}}
    for bad in ([], {"role": "trainer", "received": "many"}, {"role": "vehicle", "rejected": {"a:b": None}}):
        with pytest.raises(ValueError):
            parse_stats(bad)


def test_the_up_summary_built_from_merged_stats_round_trips(federation, tmp_path):
    from deploy.commands import print_summary

    stats = {"aggregator": merge_incarnations([None, as_json(federation.aggregator.stats())])}
    for x in SITES:
        stats[f"trainer-{x}"] = merge_incarnations([as_json(federation.trainers[x].stats())])
        stats[f"vehicle-{x}"] = merge_incarnations([as_json(federation.vehicles[x].stats())])
    rounds = completed_rounds(by_round(stats["aggregator"].rounds), stats["aggregator"].next_round - 1)
    summary = UpSummary(
        endpoint="tcp/127.0.0.1:7447", wall_s=3.2, exit_codes={name: 0 for name in stats}, rounds_completed=len(rounds),
        rounds=rounds, tiers={name: {"restarts": 0, "exits": [], "final": 0, "stats_missing": 0} for name in stats}, gave_up=None,
        refusals={name: s.rejected for name, s in stats.items()}, strategy="density", discard_factor=0.5, topology="single",
        links={"VI->ET": {"messages": 10, "bytes": 4000}}, by_kind={"experience": {"messages": 10, "bytes": 4000}},
        intersections={x: intersection_summary(x, d, stats[f"vehicle-{x}"], stats[f"trainer-{x}"], [], rounds) for x, d in SITES.items()},
    )
    summary.global_model = str(tmp_path / "global_model.ducf")
    written = summary.to_json()
    assert "edge_cloud" not in written and "evaluation" not in written  # what this run did not have, it does not hold
    read = UpSummary.model_validate(json.loads(json.dumps(written)))
    assert read.to_json() == written and read == summary
    assert all(i.train_loss for i in read.intersections.values())  # the trainers' losses reached the summary
    with redirect_stdout(io.StringIO()) as out:
        print_summary(written, tmp_path)
    assert "density" in out.getvalue() and all(x in out.getvalue() for x in SITES)
