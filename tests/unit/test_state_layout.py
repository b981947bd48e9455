"""The state layout has one owner (common/state_layout.py): the world fills it, the record carries it,
validation bounds it and both policies scale it with the same numbers."""

from __future__ import annotations

import numpy as np
import pytest

from common import messages, policy, state_layout
from common.codec import decode, decode_experiences, encode
from common.config import ENGINES, DUCFConfig, VehicleParams, WorldParams, load_config
from common.state_layout import (ACTION_SCALE, EXPERIENCE_RECORD, EXPERIENCE_WIRE_VERSIONS, FEATURE_SCALE,
                                 FEATURES_PER_VEHICLE, LAYOUTS, NEIGHBOURS_IN_LAYOUT, STATE_DIM, VEHICLE_SCALE,
                                 experience_records, feature_names, observed_bounds, plausible_bounds, record_columns)
from common.validation import ROW_REASONS, Bounds, experience_record_problems
from vehicle_interactor.world import DEFAULT_ENGINE, World

W = WorldParams()


def world_states(features: str, n: int = 3000) -> np.ndarray:
    """States the world observes for layout `features`, a busy and a quiet intersection."""
    world, out = World(load_config(overrides={"state.features": features}), [2100.0, 300.0], seed=5), []
    while sum(len(s) for s in out) < n:
        exp = world.step("rule", want_experience=True)
        if exp is not None:
            out.append(exp.state)
    return np.concatenate(out)


@pytest.mark.parametrize("features", LAYOUTS)
def test_the_world_fills_every_block_the_layout_names(features):
    states = world_states(features)
    names = feature_names(features)
    assert states.shape[1] == STATE_DIM == len(names) == FEATURE_SCALE.size
    assert len(names) == len(set(names)) and names[:FEATURES_PER_VEHICLE] == tuple(f"ego.{f}" for f in state_layout.EGO_FEATURES)
    n = NEIGHBOURS_IN_LAYOUT[features]
    assert sum(name.endswith(".gap") for name in names) == n
    low, high = observed_bounds(W, DUCFConfig().state.pad_gap, features)
    assert ((states >= low.astype(np.float32)) & (states <= high.astype(np.float32))).all()
    last = states[:, -FEATURES_PER_VEHICLE:]
    if features == "reservation":  # the slot: its flag is 0 or 1, and a vehicle that holds one sees R > 0
        assert set(np.unique(last[:, 3])) <= {0.0, 1.0} and (last[last[:, 3] == 1, 2] > 0).all()
    else:  # a sixth vehicle: its gap is a distance or the pad
        assert (np.abs(last[:, 0]) <= high[-4]).all() and (last[:, 0] == DUCFConfig().state.pad_gap).any()


@pytest.mark.parametrize("features", LAYOUTS)
def test_a_record_round_trips_through_the_codec_and_back_into_columns(features):
    rng = np.random.default_rng(1)
    states, actions, losses = rng.normal(size=(3, STATE_DIM)), rng.uniform(-3, 3, 3), np.array([0.1, np.nan, 2.0])
    records = experience_records(states, actions, losses, 4.5, 7, features)
    assert EXPERIENCE_RECORD.itemsize == 118 and (records["version"] == EXPERIENCE_WIRE_VERSIONS[features]).all()
    batch = decode(encode(messages.ExperienceBatch(intersection="A", vehicle_ids=("v1", "v2", "v3"), records=records.tobytes())),
                   messages.ExperienceBatch)
    for data in (records.tobytes(), batch.records):  # one vehicle key's records, or a batch's
        back = record_columns(decode_experiences(data, features))
        assert np.array_equal(back.states, states.astype(np.float32)) and np.array_equal(back.rule_actions, actions.astype(np.float32))
        assert np.array_equal(back.losses, losses.astype(np.float32), equal_nan=True) and (back.sim_times == 4.5).all()


def test_messages_and_policy_re_export_the_owner_s_names():
    assert messages.STATE_DIM is state_layout.STATE_DIM and messages.EXPERIENCE_RECORD is EXPERIENCE_RECORD
    assert messages.experience_records is experience_records and policy.FEATURE_SCALE is FEATURE_SCALE
    assert policy.ACTION_SCALE == ACTION_SCALE and messages.RESERVATION_HORIZON_S == state_layout.RESERVATION_HORIZON_S


@pytest.mark.parametrize("features", LAYOUTS)
def test_validation_takes_what_the_world_observes_and_refuses_each_value_past_its_bound(features):
    cfg = load_config(overrides={"state.features": features})
    bounds = Bounds.from_config(cfg)
    observed, plausible = observed_bounds(W, cfg.state.pad_gap, features), plausible_bounds(W, cfg.state.pad_gap, features)
    assert (plausible[0] <= observed[0]).all() and (plausible[1] >= observed[1]).all()
    for edge, beyond in ((observed[0], plausible[0] - 0.01), (observed[1], plausible[1] + 0.01)):
        for i in range(STATE_DIM):
            state = (observed[0] + observed[1]) / 2
            for value, reason in ((edge[i], -1), (beyond[i], ROW_REASONS.index("state_out_of_range"))):
                state[i] = value
                records = experience_records(state, [0.0], None, 1.0, 0, features)
                assert experience_record_problems(bounds, records)[0] == reason, (feature_names(features)[i], value)


def test_both_policies_and_the_export_scale_inputs_by_the_owner_s_constants():
    torch = pytest.importorskip("torch")
    from edge_trainer.policy_net import PolicyNet

    assert VEHICLE_SCALE == (W.lane_length, W.v_max, W.a_max, W.a_max) and ACTION_SCALE == W.a_max == -W.a_min
    arrays = policy.initial_arrays(2)
    w1 = policy.inference_constants(arrays)["w1"]
    assert np.array_equal(w1, (arrays["fc1.weight"] / FEATURE_SCALE).T)  # NumpyPolicy's first layer
    net = PolicyNet()
    assert torch.equal(net.inv_scale, torch.from_numpy(1.0 / FEATURE_SCALE))
    pytest.importorskip("onnx")
    from deploy.export import policy_graph

    meta = {p.key: p.value for p in policy_graph(arrays, metadata={"state_features": "paper"}).metadata_props}
    assert meta["feature_scale"] == " ".join(f"{v:g}" for v in FEATURE_SCALE)  # the export's first layer is w1
    assert meta["state_feature_names"].split() == list(feature_names("paper"))


def test_one_default_engine_per_caller_as_the_docstrings_say():
    cfg = DUCFConfig()
    assert World(cfg, [300.0]).engine == DEFAULT_ENGINE == "compiled" and DEFAULT_ENGINE in ENGINES
    assert VehicleParams().engine == "numpy"  # the vehicle daemon's: a lean process (docs/DESIGN-CHOICES.md)
    assert "compiled" in VehicleParams.model_fields["engine"].description  # it says what a World does instead
