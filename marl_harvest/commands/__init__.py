"""The command line's commands, one module per command or group, each thin over the library.

Every module has ``add_commands(subparsers)``; :data:`COMMAND_MODULES` lists them in the order
``marl-harvest --help`` shows them.
"""

from __future__ import annotations

from marl_harvest.commands import (
    bench,
    experiment,
    physics,
    replay,
    run,
    simulate,
    solve,
    train,
)

COMMAND_MODULES = (run, solve, bench, train, replay, simulate, physics, experiment)

__all__ = ["COMMAND_MODULES"]
