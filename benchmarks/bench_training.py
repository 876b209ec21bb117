"""Training throughput of this checkout against another git revision, in alternating turns.

    python benchmarks/bench_training.py --against REV [--formulation multi|single]
        [--rounds 3] [--threads 1] [--updates 3] [--sample-size N]
        [--scenarios scenarios/cube10_2arm.toml,scenarios/cube20_2arm.toml]

Each measurement is a fresh process running the training probe of ``marl-harvest bench
training`` (``marl_harvest.commands.bench.TRAIN_PROBE``: the default config, seconds per
update on the process's CPU clock, the first update left out) on either this checkout's
package or REV's (``git archive REV marl_harvest``, extracted to a temporary folder). The two
codes take turns, in alternating order, best of ``--rounds`` each, so that the machine's load
hits both alike; the ratio is the figure. This is repository tooling: it needs git and this
checkout, so it is not part of the package (``marl-harvest bench training`` measures the
installed code alone).
"""

from __future__ import annotations

import io
import math
import subprocess
import sys
import tarfile
import tempfile
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from marl_harvest.argtypes import ArgumentParser, positive_int  # noqa: E402
from marl_harvest.commands.bench import TRAINING_SCENARIOS, train_probe  # noqa: E402
from marl_harvest.errors import HarvestError  # noqa: E402
from marl_harvest.scenario import load_scenario  # noqa: E402


def code_at(revision: str, into: Path) -> Path:
    """The package as it was at git ``revision`` of this checkout, extracted under ``into``."""
    try:
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", revision, "marl_harvest"],
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        err = getattr(e, "stderr", b"") or b""
        why = (err.decode(errors="replace") if isinstance(err, bytes) else err).strip()
        raise HarvestError(
            f"--against {revision}: not a git revision of this checkout "
            f"({(why.splitlines() or [str(e)])[0]})"
        ) from None
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(into, filter="data")
    return into


def compare(
    against: str,
    scenarios: Sequence[str],
    formulation: str = "multi",
    updates: int = 3,
    rounds: int = 3,
    threads: int = 1,
    sample_size: int | None = None,
) -> str:
    """Episodes per second of REV and of this checkout per scenario, and the ratio, as a
    Markdown table (best of ``rounds`` each, in alternating turns)."""
    from marl_harvest.train import TrainConfig

    for s in scenarios:  # a bad file is one line here, not a traceback from a child
        load_scenario(s)
    episodes = sample_size or TrainConfig().sample_size
    head = f"| scenario | {against}: episodes / s | this code: episodes / s | ratio |"
    lines = [head, "|---|---|---|---|"]
    clock = ""
    with tempfile.TemporaryDirectory() as tmp:
        old = code_at(against, Path(tmp))
        for sc in scenarios:
            best = {"old": math.inf, "new": math.inf}
            for r in range(rounds):  # alternating turns (and order), so load hits both alike
                for which in ("new", "old") if r % 2 == 0 else ("old", "new"):
                    code = None if which == "new" else old
                    clock, t = train_probe(code, sc, formulation, updates, threads, sample_size)
                    best[which] = min(best[which], t)
            lines.append(
                f"| {Path(sc).stem} | {episodes / best['old']:,.0f} | "
                f"{episodes / best['new']:,.0f} | {best['old'] / best['new']:.2f}x |"
            )
    unit = "CPU" if clock == "cpu_s" else "wall"
    return (
        "\n".join(lines) + f"\n({unit} seconds per update, {threads} thread(s), best of {rounds})"
    )


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="bench_training.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--against", required=True, metavar="REV", help="a git revision")
    p.add_argument("--formulation", choices=["multi", "single"], default="multi")
    p.add_argument(
        "--scenarios",
        metavar="TOML,...",
        help="scenario files (default: scenarios/cube10_2arm.toml,scenarios/cube20_2arm.toml)",
    )
    p.add_argument("--rounds", type=positive_int, default=3, help="turns of each code, best kept")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument("--updates", type=positive_int, default=3, help="timed updates per turn")
    p.add_argument("--sample-size", type=positive_int, help="episodes per update")
    args = p.parse_args(argv)
    names = args.scenarios.split(",") if args.scenarios else []
    scenarios = [s for s in names if s] or [
        str(ROOT / "scenarios" / f"{s}.toml") for s in TRAINING_SCENARIOS
    ]
    try:
        table = compare(
            args.against,
            scenarios,
            args.formulation,
            args.updates,
            args.rounds,
            args.threads,
            args.sample_size,
        )
    except HarvestError as e:
        print(f"bench_training.py: error: {e}", file=sys.stderr)
        return 2
    print(f"training throughput, default config, {args.threads} thread(s), against {args.against}")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
