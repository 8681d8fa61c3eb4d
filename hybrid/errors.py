"""The errors a command reports as one line (``error: ...`` on stderr, exit status 2).

Every error that a user's input or a run's state can cause derives from :class:`HybridError`; the commands
catch that one class (``hybrid.cli.run_command``). Each also derives from the built-in type that fits it,
so library callers can catch ``ValueError`` / ``RuntimeError`` as usual. Messages name the file and say what
is wrong and what to do.
"""

from __future__ import annotations

__all__ = [
    "HybridError",
    "ConfigError",
    "SequenceError",
    "CheckpointError",
    "TrainingError",
    "ReconstructionError",
    "EvaluationError",
    "DeviceError",
    "OutputError",
]


class HybridError(Exception):
    """Base of the errors a command prints as one message and exits with status 2."""


class ConfigError(HybridError, ValueError):
    """A config file or override that does not fit the config schema."""


class SequenceError(HybridError, ValueError):
    """Bad or missing sequence input; the message names the file and what is wrong."""


class CheckpointError(HybridError, ValueError):
    """A checkpoint that is missing, unreadable, of another format version or of another model."""


class TrainingError(HybridError, RuntimeError):
    """A run that cannot go on (NaN loss, missing teacher, ...); the message says why."""


class ReconstructionError(HybridError, RuntimeError):
    """A reconstruction that cannot be made (bad input, failed estimation); the message says what to do."""


class EvaluationError(HybridError, RuntimeError):
    """An evaluation that cannot be made (missing files, mismatching ground truth); the message says why."""


class DeviceError(HybridError, RuntimeError):
    """A requested compute device (cuda, mps) that this machine does not have."""


class OutputError(HybridError, ValueError):
    """An output location that would cost data (it is, contains or lies inside an input; it holds files this
    tool did not write) or that cannot be written."""
