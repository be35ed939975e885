"""The thinking layer: a Continuous Thought Machine that predicts the outcome of each tool call before it runs.

Paper module → class (one equation each, see the docstrings):

* sensor ingestion: ``GateInputs``, ``pack_rgbd``
* perception encoder: ``VisionBackbone``, ``JointAngleMLP``, ``SpectroCNN`` (``LogSpectrogram``), ``CallEncoder``
  (our extension), ``FusionDense``, together ``PerceptionEncoder``
* tick-slab runtime: ``Synapse``, ``LowRankNeuronModels`` (+ ``push_history``), ``Synchrony``, ``CertaintyHead``
* slab builder / branches: ``BranchStarts``, ``ThoughtState``
* consensus aggregator: ``consensus_merge``
* emotional state loop: ``AffectDecoder``, ``CertaintyModulator``, the gated carry in ``CTMGate``
* the whole: ``ContinuousThoughtMachine``; at run time ``CTMGate`` (halting, timeout safe-pass, persistent state)
  and ``policy_gate``
"""

from .affect import AffectDecoder, CertaintyModulator
from .branches import BranchStarts, ThoughtState
from .certainty import CertaintyHead, normalised_certainty
from .config import OUTCOMES, RUNTIME_FIELDS, CTMConfig
from .consensus import consensus_merge, consensus_weights
from .dataset import GateDataset, split_by_scene, write_dataset
from .encoders import (
    CallEncoder,
    FusionDense,
    JointAngleMLP,
    LogSpectrogram,
    PerceptionEncoder,
    SpectroCNN,
    VisionBackbone,
)
from .evaluate import EvaluationReport, evaluate
from .exceptions import CTMError, DatasetError, InputShapeError, WeightsError
from .metrics import auroc, balanced_accuracy, expected_calibration_error, reliability
from .model import ContinuousThoughtMachine
from .neuron_models import LowRankNeuronModels, push_history
from .policy import GateDecision, policy_gate
from .runtime import CTMGate
from .sensors import MAX_DEPTH_M, GateInputs, pack_rgbd
from .synapse import Synapse
from .synchrony import Synchrony, neuron_pairs
from .train import TrainReport, TrainSettings, ctm_loss, train
from .verdict import SlabTrace, Verdict
from .weights import load_weights, save_weights, weights_metadata

__all__ = [
    "OUTCOMES", "RUNTIME_FIELDS", "MAX_DEPTH_M",
    "AffectDecoder", "BranchStarts", "CTMConfig", "CTMError", "CTMGate", "CallEncoder", "CertaintyHead",
    "CertaintyModulator", "ContinuousThoughtMachine", "DatasetError", "EvaluationReport", "FusionDense",
    "GateDataset", "GateDecision", "GateInputs", "InputShapeError", "JointAngleMLP", "LogSpectrogram",
    "LowRankNeuronModels", "PerceptionEncoder", "SlabTrace", "SpectroCNN", "Synapse", "Synchrony", "ThoughtState",
    "TrainReport", "TrainSettings", "Verdict", "VisionBackbone", "WeightsError",
    "auroc", "balanced_accuracy", "consensus_merge", "consensus_weights", "ctm_loss", "evaluate",
    "expected_calibration_error", "load_weights", "neuron_pairs", "normalised_certainty", "pack_rgbd",
    "policy_gate", "push_history", "reliability", "save_weights", "split_by_scene", "train", "weights_metadata",
    "write_dataset",
]
