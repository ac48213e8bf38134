"""Sizes the experiments refuse to exceed, shared by ``compare``, ``track`` and ``campaign`` (a leaf module).

Each is checked before any run starts, so that a typo (``duration = 1e6``, ``samples = 10**12``) is one
clear error at load rather than a MemoryError, a full disk or a hang hours later.
"""

from __future__ import annotations

__all__ = ["MAX_CAMPAIGN_SAMPLES", "MAX_INPUT_FILE_BYTES", "MAX_NAME_LENGTH", "MAX_SAMPLES_PER_RUN"]

#: Most samples one run may have (duration / dt): about 9 hours at 33 ms. A run's record holds about
#: 0.5 kB a sample (0.5 GB here) and its CSV about as much on disk.
MAX_SAMPLES_PER_RUN = 1_000_000
#: Most samples one campaign may have (``samples``, ``--samples``): the task list and the table are held
#: in memory (about 1 kB a row).
MAX_CAMPAIGN_SAMPLES = 1_000_000
#: Largest scenario or campaign file read (bytes); only regular files are read (not a FIFO, not /dev/zero).
MAX_INPUT_FILE_BYTES = 16 * 1024 * 1024
#: Longest scenario name (characters): it is part of file names (``<scenario>_<controller>.csv``, with a
#: temporary ``.<name>.partial-<pid>`` form while written), which most file systems limit to 255 bytes.
MAX_NAME_LENGTH = 100
