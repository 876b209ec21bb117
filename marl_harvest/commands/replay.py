"""``marl-harvest replay``: read an episode log back, summarise it, check it, draw it;
``marl-harvest layout``: the Foxglove layout for any number of arms.

  marl-harvest replay LOG.mcap [--check] [--png OUT.png [--at T]]
  marl-harvest layout --arms M --out FILE.json

``replay --check`` exits 0 when the log is a complete, valid episode, 1 when a check fails
(including a run cut short or a chunk lost to corruption), 2 on bad input (a missing file,
not an MCAP file, a file over the reader's limits, a message that does not decode or breaks
its schema: one line naming the file, the message's index and its topic). Every command reads
the log through :func:`marl_harvest.logging.replay.read_log`, which decodes each message once.
"""

from __future__ import annotations

import argparse
from typing import Any

from marl_harvest.argtypes import non_negative_float
from marl_harvest.atomic import OutputGate
from marl_harvest.errors import HarvestError


def add_commands(subparsers: Any) -> None:
    r = subparsers.add_parser("replay", help="summarise an episode log (.mcap); --check it")
    r.add_argument("log", help="an .mcap file written by simulate --log or the recorder")
    r.add_argument("--check", action="store_true", help="validate it (exit 1 if a check fails)")
    r.add_argument("--png", help="also draw the logged scene to this PNG (needs matplotlib)")
    r.add_argument(
        "--at", type=non_negative_float, help="sim time of the drawing (default: half the run)"
    )
    r.set_defaults(func=cmd_replay)

    lay = subparsers.add_parser("layout", help="write the Foxglove layout for M arms")
    lay.add_argument("--arms", type=int, required=True, help="number of arms (1 to 64)")
    lay.add_argument("--out", required=True, help="layout JSON to write")
    lay.set_defaults(func=cmd_layout)


def cmd_replay(args: argparse.Namespace) -> int:
    from marl_harvest.logging.replay import check_log, episode_of, format_summary, read_log

    gate = OutputGate(args.log)
    if args.png:  # before the reading: never over the log itself, never through a link
        gate.check(args.png, "--png")
    log = read_log(args.log)
    ep = episode_of(log)
    print(format_summary(log, ep))
    if args.png:
        from marl_harvest.logging.render import draw_scene

        try:
            with gate:
                print(f"drew {draw_scene(log, args.png, at=args.at)}")
        except ValueError as e:
            raise HarvestError(str(e)) from None
    if not args.check:
        return 0
    problems = check_log(log, ep)
    for p in problems:
        print(f"check: {p}")
    print("check: ok" if not problems else f"check: FAILED ({len(problems)} problems)")
    return 1 if problems else 0


def cmd_layout(args: argparse.Namespace) -> int:
    from marl_harvest.logging.layout import write_layout

    OutputGate().check(args.out, "--out")
    print(f"wrote {write_layout(args.out, args.arms)} ({args.arms} arms)")
    return 0
