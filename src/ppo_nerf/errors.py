"""User-facing errors: the CLI prints them as one line and exits non-zero."""

# What str.splitlines() splits on, each written as its escape: a message quotes names out of the
# user's files (a frame's file_path, an image named "r\r0.png") and must stay one line all the same.
_LINE_BREAKS = str.maketrans({c: ascii(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"})


class PPONeRFError(Exception):
    """A problem with the user's input (a file, a flag, a checkpoint), not a bug.

    The message is one line that names the file and the problem; line breaks in it (from a quoted
    file name) are escaped.
    """

    def __init__(self, message: str):
        super().__init__(str(message).translate(_LINE_BREAKS))


class DatasetError(PPONeRFError):
    """A dataset folder, its JSON or one of its images is missing or broken."""


class CheckpointError(PPONeRFError):
    """A run folder, its config.json or a checkpoint is missing or corrupt."""


class TrainingError(Exception):
    """A run that could not go on through no mistake of the user's input (non-finite values that
    persist, a disk that filled up): the CLI prints it as one line and exits with code 1, and the
    last good checkpoint is left as it was."""
