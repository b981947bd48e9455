"""The model lineage core alone: which model the vehicles drive, offered edge and global models in any order."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_interactor.lineage import GLOBAL_LOOKUP_EVERY_S, TAKEN, ModelLineage, passed_over, refused

STEP = 3  # limits.max_version_step, small so that sequences reach its edge


def driven(lineage: ModelLineage) -> tuple:
    return lineage.source, lineage.model_version, lineage.global_version, lineage.policy


def test_the_first_edge_model_may_have_any_version_later_ones_move_in_bounded_steps():
    lineage = ModelLineage(STEP)
    assert lineage.offer_edge(10**9, 10**6, "m1") == TAKEN  # a restarted vehicle meets a trainer far into its run
    assert driven(lineage) == ("edge", 10**9, 10**6, "m1")
    assert lineage.offer_edge(10**9 + STEP + 1, 10**6, "m2") == refused("version_out_of_step")
    assert lineage.offer_edge(10**9 + 1, 10**6 + STEP + 1, "m2") == refused("version_out_of_step")
    assert lineage.offer_edge(10**9 + STEP, 10**6 + STEP, "m2") == TAKEN
    assert driven(lineage) == ("edge", 10**9 + STEP, 10**6 + STEP, "m2")


def test_an_edge_model_of_an_older_global_is_refused_an_older_edge_version_passed_over():
    lineage = ModelLineage(STEP)
    lineage.offer_edge(5, 2, "m5")
    assert lineage.offer_edge(6, 1, "m6") == refused("older_global")
    assert lineage.offer_edge(4, 2, "m4") == passed_over("older_version")  # the trainer's earlier publication, late
    assert driven(lineage) == ("edge", 5, 2, "m5")
    assert lineage.offer_edge(5, 2, "again") == TAKEN  # a re-publication of the version driven is taken again
    assert lineage.offer_edge(7, 3, "m7") == TAKEN and lineage.position() == (3, 7)


def test_global_models_are_driven_only_while_no_trainer_is_alive():
    lineage = ModelLineage(STEP)
    lineage.trainer_up(True)
    assert not lineage.takes_globals and lineage.offer_global(3, "g3") == passed_over("trainer_alive")
    assert lineage.source is None
    lineage.trainer_up(False)
    assert lineage.offer_global(3, "g3") == TAKEN  # the first one: any version
    assert lineage.offer_global(3, "again") == passed_over("not_newer")
    assert lineage.offer_global(2, "g2") == passed_over("not_newer")
    assert lineage.offer_global(3 + STEP + 1, "forged") == refused("version_out_of_step")
    assert lineage.offer_global(3 + STEP, "g6") == TAKEN
    assert driven(lineage) == ("global", 0, 3 + STEP, "g6")


def test_an_edge_model_after_a_global_one_starts_a_new_lineage():
    """model_version may fall here (the trainer that adopted the global model numbers its own), the position may not."""
    lineage = ModelLineage(STEP)
    lineage.offer_edge(50, 2, "e50")
    assert lineage.offer_global(3, "g3") == TAKEN and lineage.position() == (3, 0)
    assert lineage.offer_edge(60, 2, "e60") == refused("older_global")
    assert lineage.offer_edge(1, 3, "e1") == TAKEN
    assert driven(lineage) == ("edge", 1, 3, "e1")


def test_a_model_file_counts_as_a_global_model():
    lineage = ModelLineage(STEP)
    lineage.start_from_file(10, "file")
    assert lineage.offer_edge(1, 0, "fresh") == refused("older_global")  # a fresh trainer's random start
    assert lineage.offer_edge(1, 10 + STEP + 1, "far") == refused("version_out_of_step")
    assert lineage.offer_edge(10**6, 10, "e") == TAKEN  # a file's model has no edge version to step from
    assert driven(lineage) == ("edge", 10**6, 10, "e")


def test_the_global_lookup_runs_with_no_trainer_until_answered_at_most_every_two_seconds():
    lineage = ModelLineage(STEP)
    assert lineage.global_lookup_due(0.0)
    lineage.global_looked_up(0.0, answered=False)
    assert not lineage.global_lookup_due(GLOBAL_LOOKUP_EVERY_S - 0.01) and lineage.global_lookup_due(GLOBAL_LOOKUP_EVERY_S)
    lineage.trainer_up(True)
    assert not lineage.global_lookup_due(100.0)
    lineage.trainer_up(False)
    lineage.global_looked_up(100.0, answered=True)
    assert not lineage.global_lookup_due(1000.0)  # answered: the aggregator's publications follow
    lineage.trainer_up(True)
    lineage.trainer_up(False)  # a trainer gone: ask again
    assert lineage.global_lookup_due(1000.0)


def near(version: int):
    """A version a few steps either side of ``version`` (the rules' edges), or one anywhere."""
    return st.one_of(st.integers(-2, STEP + 2).map(lambda d: max(0, version + d)), st.sampled_from([0, 10**6, 2**40]))


@settings(max_examples=200)
@given(start_file=st.one_of(st.none(), st.integers(0, 12)), data=st.data())
def test_versions_on_the_road_only_grow(start_file, data):
    """The invariants of vehicle_interactor/lineage.py's docstring, over any sequence of offers."""
    lineage = ModelLineage(STEP)
    if start_file is not None:
        lineage.start_from_file(start_file, "file")
    for i in range(data.draw(st.integers(0, 40))):
        before, position, was_alive = driven(lineage), lineage.position(), lineage.trainer_alive
        source, version, global_version, _ = before
        policy = f"model {i}"
        kind = data.draw(st.sampled_from(["edge", "global", "alive"]))
        if kind == "alive":
            lineage.trainer_up(data.draw(st.booleans()))
            assert driven(lineage) == before
            continue
        if kind == "edge":
            offer = (data.draw(near(version)), data.draw(near(global_version)))
            decision = lineage.offer_edge(*offer, policy)
        else:
            offer = (data.draw(near(global_version)),)
            decision = lineage.offer_global(*offer, policy)
        if not decision.taken:
            assert driven(lineage) == before  # nothing refused or passed over changes what is driven
            continue
        assert lineage.policy == policy
        if kind == "edge":
            assert (lineage.source, lineage.model_version, lineage.global_version) == ("edge", *offer)
        else:
            assert not was_alive and (lineage.source, lineage.model_version, lineage.global_version) == ("global", version, *offer)
        assert lineage.global_version >= global_version  # 1
        if source == "edge" and lineage.source == "edge":
            assert version <= lineage.model_version <= version + STEP  # 2 and 4
        assert lineage.position() >= position  # 3
        if source is not None:
            assert lineage.global_version <= global_version + STEP  # 4
        assert lineage.source is not None  # 5
    assert (lineage.policy is None) == (lineage.source is None)
