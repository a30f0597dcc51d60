"""How every `ppo-nerf` command exits: the one home of the numbers.

- ``DONE`` 0: the command did what it was asked.
- ``FAILURE`` 1: a run that could not go on (a TrainingError), or a bug: one line, ``--debug`` for the
  traceback.
- ``USER_ERROR`` 2: the user's mistake (a bad dataset, flag, run folder or checkpoint, a port in use: a
  PPONeRFError, one line that names the file and the problem).
- ``SIGINT`` 130 / ``SIGTERM`` 143: interrupted by that signal (128 + the signal's number, as shells
  report it); a training run saves a checkpoint first (engine/signals.py).

cli.py turns errors into these, the trainer's ``stopped_by`` maps to ``BY_SIGNAL``, and README.md ("Exit
codes") says the same to users. The layer: 0 (imports nothing), so any module may use it.
"""

DONE = 0
FAILURE = 1
USER_ERROR = 2
SIGINT = 130
SIGTERM = 143

BY_SIGNAL = {"SIGINT": SIGINT, "SIGTERM": SIGTERM}
"""The exit code after a signal, by the signal's name (what ``train_summary.json``'s ``stopped_by`` holds)."""

HELP = (f"exit codes: {DONE} done, {FAILURE} failure, {USER_ERROR} user error, {SIGINT}/{SIGTERM} interrupted "
        "(SIGINT/SIGTERM)")
"""The line `ppo-nerf --help` ends with."""
