"""The exceptions of :mod:`experiments` (a leaf module: it imports nothing of the package)."""

from __future__ import annotations


class ConfigError(ValueError):
    """A scenario file that cannot be used; the message says where and why."""


class CampaignError(Exception):
    """A campaign that cannot run as asked (unreachable scheduler, a folder of another campaign, ...)."""


class UsageError(Exception):
    """A bad name or file given on the command line (exit code 2)."""


class Interrupted(Exception):
    """Ctrl-C during a command; the message says what its output folder holds (exit code 130)."""


class RunError(Exception):
    """A command that stopped part-way (a full disk, every worker gone, a worker killed); the message says
    what was kept (exit code 1)."""
