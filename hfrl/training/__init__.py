"""Training (paper §2.4, Algorithm 1, Table 4): the configuration, replay, normalisers, symmetry and the trainer.

Imports only :mod:`hfrl.physics` and :mod:`hfrl.agents`.
"""

from hfrl.training.config import TrainConfig
from hfrl.training.trainer import Trainer

__all__ = ["TrainConfig", "Trainer"]
