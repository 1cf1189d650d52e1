"""Command line of the driving env: ``python -m sb3_gps.envs.driving record [options]``."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path


def build_parser() -> argparse.ArgumentParser:
    """The command line.

    :return: the parser.
    """
    parser = argparse.ArgumentParser(prog="python -m sb3_gps.envs.driving", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="drive with the keyboard (arrows; Esc stops) and record demos")
    rec.add_argument("--out", type=Path, default=Path("driving_demos.npz"), help="demo file to write (.npz)")
    rec.add_argument("--episodes", type=int, default=1, help="number of 13 s episodes")
    rec.add_argument("--scenario-seed", type=int, default=0, help="seed of the traffic")
    rec.add_argument("--horizon", type=int, default=130, help="steps per episode (0.1 s each)")
    rec.add_argument("--style", default="human", help="style label stored in the file")
    rec.add_argument("--seed", type=int, default=None, help="seed of the random starts")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    :param argv: arguments (``None``: ``sys.argv``).
    :return: the exit status (0 when something was recorded, 1 otherwise).
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    from sb3_gps.envs.driving.record import record

    demos = record(args.out, args.episodes, args.scenario_seed, args.horizon, args.style, args.seed)
    return 0 if demos is not None else 1


if __name__ == "__main__":
    raise SystemExit(main())
