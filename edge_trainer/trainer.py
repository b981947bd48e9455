"""Imitation learning on the edge: MSE to the rule's action (Eq. 7) and the loss threshold (Eq. 13).

Pure parts of the edge trainer: no Zenoh, no store. The daemon samples batches, calls
:meth:`ImitationTrainer.train_step`, feeds the per-sample losses it returns to :func:`eq13_threshold`
and publishes the result as ``Th`` to its vehicles.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping

import numpy as np
import torch

from common.codec import CodecError
from common.config import LearningParams
from common.messages import STATE_DIM
from edge_trainer.policy_net import PolicyNet, load_arrays, make_policy, policy_arrays

log = logging.getLogger(__name__)


def eq13_threshold(losses: np.ndarray, discard_factor: float) -> float | None:
    """Eq. 13 (``eq:th_cal``): Th = sort(losses)[⌊p·B⌋], the ⌊p·B⌋-th smallest loss (0-based) of a batch.

    Vehicles upload an experience only when its loss exceeds Th, so about a fraction p of them is
    discarded. With p = 0 there is no threshold (None): everything is uploaded (docs/ARCHITECTURE.md, "Tiers").
    """
    if not 0.0 <= discard_factor < 1.0:
        raise ValueError(f"discard_factor p must lie in [0, 1), got {discard_factor}")
    losses = np.asarray(losses, dtype=np.float64)
    if losses.ndim != 1 or losses.size == 0:
        raise ValueError(f"losses must be a non-empty vector, got shape {losses.shape}")
    if not np.isfinite(losses).all():
        raise ValueError("losses contain NaN or inf")
    if discard_factor == 0.0:
        return None
    # The tiny slack keeps p·B that should be an integer (0.29·100 = 28.999…) from rounding down a step.
    index = min(math.floor(discard_factor * losses.size + 1e-9), losses.size - 1)
    return float(np.sort(losses)[index])


def linear_lr(step: int, total_steps: int, lr: float, lr_final: float) -> float:
    """Learning rate at gradient step ``step``: lr at 0, linear to lr_final at total_steps, flat after."""
    if total_steps < 1:
        raise ValueError(f"total_steps must be at least 1, got {total_steps}")
    frac = min(max(step, 0) / total_steps, 1.0)
    return lr + (lr_final - lr) * frac


def _batch(states: np.ndarray, actions: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Validated float32 tensors of a batch: states (B, 24), actions (B,), all finite."""
    s = np.asarray(states, dtype=np.float32)
    a = np.asarray(actions, dtype=np.float32)
    if s.ndim != 2 or s.shape[1] != STATE_DIM or s.shape[0] == 0:
        raise ValueError(f"states must have shape (B, {STATE_DIM}) with B ≥ 1, got {s.shape}")
    if a.shape != (s.shape[0],):
        raise ValueError(f"actions must have shape ({s.shape[0]},), got {a.shape}")
    if not (np.isfinite(s).all() and np.isfinite(a).all()):
        raise ValueError("batch contains NaN or inf")
    return torch.from_numpy(s), torch.from_numpy(a)


class ImitationTrainer:
    """A policy, its Adam optimizer and the count of gradient steps taken, which drives the lr schedule.

    ``steps_taken`` is public so the daemon can restore it after a restart (it keeps it in the store's
    meta as ``train_steps``).
    """

    def __init__(self, params: LearningParams, seed: int) -> None:
        self.params = params
        self.net: PolicyNet = make_policy(seed, params.hidden)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=params.lr)
        self.steps_taken = 0

    @property
    def lr(self) -> float:
        """The learning rate the next :meth:`train_step` will use."""
        p = self.params
        return linear_lr(self.steps_taken, p.total_steps, p.lr, p.lr_final)

    def train_step(self, states: np.ndarray, actions: np.ndarray) -> tuple[float, np.ndarray]:
        """One Adam step on Eq. 7, L = (1/B) Σ (π(s_i) − a_i)².

        Returns the batch loss and the per-sample losses, both computed before the step (they are the
        losses of this batch that Eq. 13 sorts).
        """
        s, a = _batch(states, actions)
        lr = self.lr
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        per_sample = (self.net(s) - a) ** 2
        loss = per_sample.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.steps_taken += 1
        return float(loss.detach()), per_sample.detach().numpy().astype(np.float32)

    @torch.no_grad()
    def evaluate(self, states: np.ndarray, actions: np.ndarray) -> float:
        """Eq. 7's MSE on a batch, without a step."""
        s, a = _batch(states, actions)
        return float(((self.net(s) - a) ** 2).mean())

    def arrays(self) -> dict[str, np.ndarray]:
        """The policy's weights as float32 numpy copies (what goes on the wire)."""
        return policy_arrays(self.net)

    def load_arrays(self, arrays: Mapping[str, np.ndarray], reset_optimizer: bool = False) -> None:
        """Replace the weights (e.g. by a round's global model); CodecError on wrong names/shapes or NaN/inf.

        Adam's moments are kept unless ``reset_optimizer``; the count of steps taken is never touched.
        """
        if not all(np.isfinite(np.asarray(v, dtype=np.float64)).all() for v in arrays.values()):
            raise CodecError("weights contain NaN or inf")
        load_arrays(self.net, arrays)
        if reset_optimizer:
            self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.lr)
