"""Eq. 13's threshold, the lr schedule, and imitation training by Eq. 7's MSE."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.codec import CodecError
from common.config import LearningParams
from edge_trainer.trainer import ImitationTrainer, eq13_threshold, linear_lr


@pytest.fixture(autouse=True)
def one_torch_thread():
    """As the daemon runs it: tiny batches are many times slower with more than one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_eq13_by_hand():
    losses = np.random.default_rng(0).permutation(np.arange(48.0)) / 10  # sorted: 0.0, 0.1, …, 4.7
    assert eq13_threshold(losses, 0.1) == pytest.approx(0.4)  # ⌊0.1·48⌋ = 4 → index 4
    assert eq13_threshold(losses, 0.5) == pytest.approx(2.4)
    assert eq13_threshold(losses, 0.0) is None  # p = 0: upload everything
    assert eq13_threshold(np.arange(100.0), 0.29) == 29.0  # p·B = 28.999… still means 29


def test_eq13_rejects_bad_input():
    for bad in ([], [[1.0, 2.0]], [1.0, math.nan]):
        with pytest.raises(ValueError):
            eq13_threshold(np.asarray(bad), 0.1)
    for p in (-0.1, 1.0):
        with pytest.raises(ValueError, match="discard_factor"):
            eq13_threshold(np.ones(4), p)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0, 100, allow_nan=False), min_size=1, max_size=200), st.floats(0.001, 0.999))
def test_eq13_fraction_above_threshold(losses, p):
    losses = np.asarray(losses)
    th = eq13_threshold(losses, p)
    b = len(losses)
    assert np.mean(losses > th) <= 1 - math.floor(p * b) / b + 1e-12
    assert th in losses


def test_linear_lr_endpoints():
    assert linear_lr(0, 6000, 1e-3, 0.0) == 1e-3
    assert linear_lr(3000, 6000, 1e-3, 0.0) == pytest.approx(5e-4)
    assert linear_lr(6000, 6000, 1e-3, 0.0) == 0.0
    assert linear_lr(9000, 6000, 1e-3, 1e-5) == pytest.approx(1e-5)
    assert linear_lr(-5, 6000, 1e-3, 0.0) == 1e-3
    with pytest.raises(ValueError):
        linear_lr(0, 0, 1e-3, 0.0)


def synthetic_batch(n: int = 48, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """States in the documented layout and a smooth rule-like target: slow down near, speed up far."""
    rng = np.random.default_rng(seed)
    s = np.zeros((n, 24), dtype=np.float32)
    s[:, 0], s[:, 1] = rng.uniform(-5, 150, n), rng.uniform(6, 13, n)
    s[:, 4::4] = rng.uniform(-200, 200, (n, 5))
    s[:, 5::4] = rng.uniform(6, 13, (n, 5))
    a = np.clip(0.1 * (s[:, 0] - 50) / 10 - 0.2 * (s[:, 1] - 10), -3, 3).astype(np.float32)
    return s, a


def test_training_lowers_the_loss():
    trainer = ImitationTrainer(LearningParams(), seed=0)
    s, a = synthetic_batch()
    before = trainer.evaluate(s, a)
    first, per_sample = trainer.train_step(s, a)
    assert first == pytest.approx(before, rel=1e-5)  # the step's losses are the pre-step ones
    assert per_sample.shape == (48,) and per_sample.mean() == pytest.approx(first, rel=1e-5)
    for _ in range(199):
        trainer.train_step(s, a)
    assert trainer.steps_taken == 200
    assert trainer.lr == pytest.approx(linear_lr(200, 6000, 1e-3, 0.0))
    assert trainer.evaluate(s, a) < 0.2 * before


def test_same_seed_same_training():
    s, a = synthetic_batch()
    runs = []
    for _ in range(2):
        trainer = ImitationTrainer(LearningParams(), seed=3)
        losses = [trainer.train_step(s, a)[0] for _ in range(5)]
        runs.append((losses, trainer.arrays()))
    assert runs[0][0] == runs[1][0]
    for name, value in runs[0][1].items():
        np.testing.assert_array_equal(value, runs[1][1][name])


def test_arrays_round_trip_and_rejections():
    source, target = ImitationTrainer(LearningParams(), seed=1), ImitationTrainer(LearningParams(), seed=2)
    s, a = synthetic_batch()
    target.load_arrays(source.arrays())
    assert target.evaluate(s, a) == source.evaluate(s, a)
    good = source.arrays()
    with pytest.raises(CodecError, match="shape"):
        target.load_arrays({**good, "fc1.weight": np.zeros((64, 23), np.float32)})
    with pytest.raises(CodecError, match="names differ"):
        target.load_arrays({k: v for k, v in good.items() if k != "out.bias"})
    with pytest.raises(CodecError, match="NaN"):
        target.load_arrays({**good, "out.bias": np.array([np.nan], np.float32)})
    assert target.evaluate(s, a) == source.evaluate(s, a)  # a refused load changed nothing
    target.load_arrays(good, reset_optimizer=True)
    target.train_step(s, a)


def test_train_step_rejects_bad_batches():
    trainer = ImitationTrainer(LearningParams(), seed=0)
    s, a = synthetic_batch()
    with pytest.raises(ValueError, match="states must have shape"):
        trainer.train_step(s[:, :23], a)
    with pytest.raises(ValueError, match="actions must have shape"):
        trainer.train_step(s, a[:-1])
    with pytest.raises(ValueError, match="NaN"):
        trainer.train_step(s, np.where(np.arange(48) == 3, np.nan, a))
    assert trainer.steps_taken == 0
