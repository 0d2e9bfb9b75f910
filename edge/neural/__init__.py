"""Lee & Park (2000) neural augmentation of the multi-loop PI controller.

Public API: ``NeuralConfig`` (YAML block), ``NeuralController`` (the augment; states and
operator methods), ``save_checkpoint`` / ``load_checkpoint``, and ``train``.
"""

from edge.neural.augment import NeuralController, NeuralState, NeuralStatus
from edge.neural.checkpoint import load_checkpoint, save_checkpoint
from edge.neural.config import NeuralConfig, SupervisorConfig
from edge.neural.training import LoopSpec, TrainResult, build_controller, build_neural, pi_baseline, train

__all__ = [
    "LoopSpec",
    "NeuralConfig",
    "NeuralController",
    "NeuralState",
    "NeuralStatus",
    "SupervisorConfig",
    "TrainResult",
    "build_controller",
    "build_neural",
    "load_checkpoint",
    "pi_baseline",
    "save_checkpoint",
    "train",
]
