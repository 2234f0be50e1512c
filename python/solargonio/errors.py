"""Errors solargonio reports about its inputs.

`InputError` is the one exception for bad input: a missing or unreadable file,
a malformed field, an argument out of range. Its message is a single line that
names the file, field or argument and says what to do; the CLI prints it and
exits with code 2.
"""

from __future__ import annotations


class InputError(ValueError):
    """Bad input: the message names the file, field or argument and what to do.

    Parameters
    ----------
    message : str
        One line, e.g. ``"frames/0003.png: truncated PNG file; re-export the frame"``.
    """

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class DegenerateSceneError(InputError):
    """The data allow no answer (e.g. no highlights to estimate the illuminant from).

    The message says which input to give instead (e.g. ``--illuminant R,G,B``).
    """
