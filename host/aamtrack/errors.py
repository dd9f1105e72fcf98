"""Exception types of aamtrack.

Every error that a user can cause (a missing file, a malformed landmark file, a model file of
another format) is an :class:`InputError`; the command line prints its message on one line and
exits with status 2. Anything else is an internal failure (exit status 1).
"""


class AamtrackError(Exception):
    """Base class of every error raised on purpose by aamtrack."""


class InputError(AamtrackError, ValueError):
    """Bad input from the user: a file, its contents, or an option value."""


class OutputExists(InputError):
    """An output file exists and was not to be overwritten."""


class ModelFormatError(InputError):
    """A model file that cannot be loaded: truncated, of another format version, missing arrays."""


class BackendUnavailable(AamtrackError, RuntimeError):
    """The requested compute backend cannot run on this machine (no OpenCL platform, ...)."""


class OutputError(AamtrackError, OSError):
    """An output could not be written (the disk is full, ...); the message names the file."""
