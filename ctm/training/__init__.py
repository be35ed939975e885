"""Training, data generation and offline evaluation of the gate's CTM: everything of the thinking layer that is not
needed to decide at run time, and the one part of it that may read the robot layer (it drives the simulation to
label calls, and sizes the CTM's inputs after the robot's sensors). ``from ctm_mcp.ctm import CTMGate`` (the
server's gate) loads nothing of it.

==================  =================================================================================================
module              what
==================  =================================================================================================
``datagen``         ``ctm-mcp-datagen``: labelled calls from the simulation (Ray tasks, one scene each)
``dataset``         :class:`GateDataset`: the ``.npz`` of labelled calls, its held-out split by scene
``train``           the official CTM loss + the affect target, carried thought states, epoch selection on a
                    validation split of whole scenes
``train_cli``       ``ctm-mcp-train``: train, then choose ε0, fit the temperature and choose γ on the validation split
``calibrate``       ε0, the output temperature and γ, chosen on the validation split
``evaluate``        ``ctm-mcp-gate-eval``: a weights file on held-out scenes (accuracy, AUROC, calibration)
``baselines``       the call-only MLP the gate is judged against
``ablation``        ``ctm-mcp-gate-table``: the gate vs the symbolic checks, the MLP and its own ablations, on the
                    held-out test file in session mode, with scene-bootstrap intervals; the sensor test's sample
``metrics``         the metrics, with bootstrap intervals
``robot_inputs``    :func:`robot_gate_config`: the paper's constants with the G1's sensor sizes
==================  =================================================================================================
"""

from .dataset import GateDataset, split_by_scene, write_dataset
from .evaluate import EvaluationReport, evaluate
from .metrics import auroc, balanced_accuracy, expected_calibration_error, reliability
from .robot_inputs import robot_gate_config
from .train import TrainReport, TrainSettings, affect_loss, ctm_loss, train

__all__ = [
    "EvaluationReport", "GateDataset", "TrainReport", "TrainSettings", "affect_loss", "auroc", "balanced_accuracy",
    "ctm_loss",
    "evaluate", "expected_calibration_error", "reliability", "robot_gate_config", "split_by_scene", "train",
    "write_dataset",
]
