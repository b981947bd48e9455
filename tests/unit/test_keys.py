"""Key expressions: the docs/ARCHITECTURE.md "Wire" layout, parse round trips, refusal of ids that would break a key."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import keys

ids = st.from_regex(r"\A[A-Za-z0-9_-]{1,20}\Z")


def test_layout():
    assert keys.experience("x1", "v-7") == "ducf/edge/x1/vehicle/v-7/experience"
    assert keys.experience_all("x1") == "ducf/edge/x1/vehicle/*/experience"
    assert keys.experience_batch("x1") == "ducf/edge/x1/experience_batch"
    assert keys.edge_model("x1") == "ducf/edge/x1/model"
    assert keys.edge_threshold("x1") == "ducf/edge/x1/threshold"
    assert keys.edge_metrics("x1") == "ducf/edge/x1/metrics"
    assert keys.edge_metrics_all() == "ducf/edge/*/metrics"
    assert keys.CLOUD_ROUND == "ducf/cloud/round"
    assert keys.cloud_update("x1") == "ducf/cloud/update/x1"
    assert keys.cloud_update_all() == "ducf/cloud/update/*"
    assert keys.cloud_model() == "ducf/cloud/model"
    assert keys.alive(keys.ROLE_ET, "x1") == "ducf/alive/trainer/x1"
    assert keys.ALIVE_ALL == "ducf/alive/**"


@given(x=ids, vid=ids)
def test_parse_round_trips(x, vid):
    assert keys.parse_experience_key(keys.experience(x, vid)) == (x, vid)
    assert keys.parse_cloud_update_key(keys.cloud_update(x)) == x
    assert keys.parse_alive_key(keys.alive(x, vid)) == (x, vid)
    assert keys.parse_edge_key(keys.experience(x, vid)) == (x, "experience")
    for build, leaf in ((keys.experience_batch, "experience_batch"), (keys.edge_clock, "clock"), (keys.edge_model, "model"),
                        (keys.edge_threshold, "threshold"), (keys.edge_metrics, "metrics")):
        assert keys.parse_edge_key(build(x)) == (x, leaf)


@pytest.mark.parametrize("key", ["ducf/edge/x1", "ducf/edge/x1/other", "ducf/edge/x1/vehicle/v/model", "ducf/edge/a*/model",
                                 "ducf/edge/x1/model/extra", "ducf/cloud/update/x1", "other/edge/x1/model"])
def test_parse_edge_key_refuses_other_keys(key):
    with pytest.raises(ValueError, match="is not an edge key"):
        keys.parse_edge_key(key)


def test_watcher_links_cover_every_edge_leaf():
    """deploy.watcher.classify maps each leaf common/keys.py parses to a link, and each cloud key by name."""
    from deploy.watcher import EDGE_LINKS, classify

    assert set(EDGE_LINKS) == set(keys.EDGE_LEAVES)
    assert classify(keys.experience("A", "v1")) == ("VI->ET", "experience", "A")
    assert classify(keys.edge_threshold("B")) == ("ET->VI", "threshold", "B")
    assert classify(keys.edge_metrics("C")) == ("VI->monitor", "metrics", "C")
    assert classify(keys.cloud_update("D")) == ("ET->CA", "update", "D")
    assert classify(keys.CLOUD_ROUND) == ("CA->ET", "round", None)
    assert classify(keys.cloud_model()) == ("CA->ET", "model", None)
    for other in (keys.alive(keys.ROLE_VI, "A"), keys.stats(keys.ROLE_ET, "A"), "ducf/edge/A/vehicle/v*/experience"):
        assert classify(other) is None


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a*", "$x", "a b", "é", "a\n", None, 3, "a" * 65, "v" * 60_000])
def test_rejects_bad_ids(bad):
    with pytest.raises(ValueError, match=r"vehicle id must be 1 to 64 letters, digits"):
        keys.experience("x1", bad)
    with pytest.raises(ValueError, match=r"intersection id must be"):
        keys.edge_model(bad)


@pytest.mark.parametrize("key", [
    "ducf/edge/x1/model", "ducf/edge/x1/vehicle/*/experience", "ducf/edge/x1/vehicle/a/b/experience",
    "ducf/edge//vehicle/v/experience", "xducf/edge/x1/vehicle/v/experience", "ducf/edge/x1/vehicle/v/experience/",
    "ducf/edge/x1/vehicle/v/experience\n",
])
def test_parse_experience_key_rejects_others(key):
    with pytest.raises(ValueError, match=r"is not an experience key \(ducf/edge/<x>/vehicle/<vid>/experience\)"):
        keys.parse_experience_key(key)
