"""``marl-harvest``: plan, simulate, train, log and compare multi-arm harvesting robots.

This module only assembles the parser: every command lives in :mod:`marl_harvest.commands`,
one module per command or group.

  marl-harvest run                      the main job: plan a seeded apple tree with the shipped
                                        policy, compare, play it in PyBullet, log MCAP, report
  marl-harvest generate | solve | evaluate | validate    instance and plan files
  marl-harvest train | plot-training | publish           training runs and policy files
  marl-harvest simulate | replay | layout                one episode, its MCAP log
  marl-harvest physics-compare | calibrate               PyBullet against the analytic model
  marl-harvest experiment NAME                           the thesis's sweeps
  marl-harvest bench                                     throughput

Bad input (a file, key, instance, arm or action) prints one line naming it and exits 2;
an invalid plan under ``validate`` exits 1.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from marl_harvest.argtypes import ArgumentParser
from marl_harvest.atomic import exit_on_sigterm
from marl_harvest.commands import COMMAND_MODULES
from marl_harvest.errors import HarvestError


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="marl-harvest", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    for module in COMMAND_MODULES:
        module.add_commands(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    exit_on_sigterm()
    try:
        return args.func(args)
    except (HarvestError, OSError) as e:
        print(f"marl-harvest {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
