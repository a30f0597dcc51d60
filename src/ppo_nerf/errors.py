"""User-facing errors: the CLI prints them as one line and exits non-zero."""


class PPONeRFError(Exception):
    """A problem with the user's input (a file, a flag, a checkpoint), not a bug.

    The message is one line that names the file and the problem.
    """


class DatasetError(PPONeRFError):
    """A dataset folder, its JSON or one of its images is missing or broken."""


class CheckpointError(PPONeRFError):
    """A run folder, its config.json or a checkpoint is missing or corrupt."""


class TrainingError(Exception):
    """A run that could not go on through no mistake of the user's input (non-finite values that
    persist, a disk that filled up): the CLI prints it as one line and exits with code 1, and the
    last good checkpoint is left as it was."""
