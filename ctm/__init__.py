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

This package is the runtime: it never imports the robot layer. Training, data generation and offline evaluation are
:mod:`ctm_mcp.ctm.training` (``GateDataset``, ``train``, ``evaluate``, the metrics), which importing this package
does not load.
"""

from .affect import AffectDecoder, CertaintyModulator
from .branches import BranchStarts, ThoughtState
from .certainty import CertaintyHead, normalised_certainty
from .config import OUTCOMES, RUNTIME_FIELDS, CTMConfig
from .consensus import consensus_merge, consensus_weights
from .encoders import (
    CallEncoder,
    FusionDense,
    JointAngleMLP,
    LogSpectrogram,
    PerceptionEncoder,
    SpectroCNN,
    VisionBackbone,
)
from .exceptions import CTMError, DatasetError, InputShapeError, WeightsError
from .model import ContinuousThoughtMachine
from .neuron_models import LowRankNeuronModels, push_history
from .policy import GateDecision, policy_gate
from .runtime import CTMGate
from .sensors import MAX_DEPTH_M, GateInputs, pack_rgbd
from .synapse import Synapse
from .synchrony import Synchrony, neuron_pairs
from .verdict import SlabTrace, Verdict
from .weights import load_weights, save_weights, weights_metadata

__all__ = [
    "OUTCOMES", "RUNTIME_FIELDS", "MAX_DEPTH_M",
    "AffectDecoder", "BranchStarts", "CTMConfig", "CTMError", "CTMGate", "CallEncoder", "CertaintyHead",
    "CertaintyModulator", "ContinuousThoughtMachine", "DatasetError", "FusionDense", "GateDecision", "GateInputs",
    "InputShapeError", "JointAngleMLP", "LogSpectrogram", "LowRankNeuronModels", "PerceptionEncoder", "SlabTrace",
    "SpectroCNN", "Synapse", "Synchrony", "ThoughtState", "Verdict", "VisionBackbone", "WeightsError",
    "consensus_merge", "consensus_weights", "load_weights", "neuron_pairs", "normalised_certainty", "pack_rgbd",
    "policy_gate", "push_history", "save_weights", "weights_metadata",
]
