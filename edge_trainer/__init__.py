"""Edge trainer tier: the intersection's experience store, imitation trainer and Eq. 13 threshold.

What this module exports is the tier's public surface for deploy/, experiments/ and benchmarks/, which
import these names from ``edge_trainer`` and never its submodules (pyproject.toml, [tool.importlinter];
docs/ARCHITECTURE.md, "Who may import what"): the policy network an RL baseline trains in place of
imitation (so its weights drive the same NumpyPolicy) and the imitation trainer an offline probe fits.
Both need torch, as every part of this tier does. The daemon is not exported: it is started as a process.
"""

from edge_trainer.policy_net import make_policy, policy_arrays
from edge_trainer.trainer import ImitationTrainer

__all__ = ["ImitationTrainer", "make_policy", "policy_arrays"]
