"""Errors a user can cause.

Every problem that comes from the user's input (a bad path, a corrupt file, a
video without a face, silent audio ...) raises a :class:`HierfaceError`
subclass whose message says what is wrong and what to do. The command line
prints these without a traceback and exits non-zero; anything else is a bug.
"""

from __future__ import annotations


class HierfaceError(Exception):
    """Base class of every user-caused error."""

    exit_code = 2


class InputFileError(HierfaceError):
    """A file the user named is missing, unreadable, corrupt or of the wrong kind."""


class MediaError(InputFileError):
    """A video or audio file cannot be decoded, or lacks a needed stream."""


class AlignmentError(InputFileError):
    """A word-alignment file is malformed or does not fit its clip."""


class CorpusError(HierfaceError):
    """A corpus directory is missing, damaged, or holds a different corpus."""


class ModelFileError(HierfaceError):
    """A model directory is missing, damaged, of another version or of the wrong shape."""


class LandmarkError(HierfaceError):
    """Landmarking failed in a way the user can fix (no face, bad seed landmarks ...)."""


class SpecError(HierfaceError):
    """A hierarchy specification, keyframe file or tuple file is invalid."""


class AudioError(InputFileError):
    """Speech input is unreadable, empty, silent or too short."""
