"""Command line: ``python -m experiments <command>`` (alias ``wmr-mpc``).

:mod:`.commands` builds the parser and runs the commands (``compare``, ``track``, ``openloop``,
``bench``, ``campaign``); :mod:`.campaign` is the campaign command, :mod:`.args` the argument
types, :mod:`.interrupts` the Ctrl-C handling, :mod:`.progress` the progress bar.
"""

from .commands import MAX_SAMPLES_PER_RUN, build_parser, main

__all__ = ["MAX_SAMPLES_PER_RUN", "build_parser", "main"]
