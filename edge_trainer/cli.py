"""`ducf trainer`: the edge trainer daemon of one intersection."""

from __future__ import annotations

from common.runtime import intersection_daemon


def _build(cfg, bus, stop, intersection: str, density: float):
    import torch

    from edge_trainer.daemon import EdgeTrainer

    torch.set_num_threads(1)  # B = 48 steps run 10–25× slower on two threads than on one here
    return EdgeTrainer(cfg, bus, intersection, density, stop)


trainer = intersection_daemon(
    "trainer", "Store an intersection's experience, imitate the rule, and take part in federated rounds.", _build,
    allow_zero_density=False, model_key="learning.init_model_file",
)
