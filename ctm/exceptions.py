"""Named errors of the thinking layer, each with a message a user can act on."""

from __future__ import annotations


class CTMError(Exception):
    """Base class of the thinking layer's errors."""


class WeightsError(CTMError):
    """A weights file is missing, corrupted, or was trained for another configuration."""


class DatasetError(CTMError):
    """A dataset file is missing arrays or holds arrays of the wrong shape or type."""


class InputShapeError(CTMError, ValueError):
    """Sensor or call tensors do not have the shapes the configuration asks for."""
