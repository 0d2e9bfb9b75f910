"""Lee & Park (2000) neural augmentation of the multi-loop PI controller.

Public API: ``NeuralConfig`` (YAML block), ``NeuralController`` (the augment; states and
operator methods), ``save_checkpoint`` / ``load_checkpoint``. Training on the simulator
is application layer: ``edge.training``.
"""

from edge.neural.augment import NeuralController, NeuralState, NeuralStatus
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.neural.config import NeuralConfig, SupervisorConfig

__all__ = [
    "NeuralConfig",
    "NeuralController",
    "NeuralState",
    "NeuralStatus",
    "SupervisorConfig",
    "load_checkpoint",
    "save_checkpoint",
]
