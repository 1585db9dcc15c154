"""`ablate` / `python -m ablate`: one subcommand per stage.

Each subcommand lives in its own module, which exposes `add_arguments(parser)` and
`main(args) -> int`; modules are imported only when their subcommand runs, so `ablate list`
never pays for the simulator.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ablate.config import ConfigError

COMMANDS = {
    "run": ("ablate.pipeline", "collect -> train -> evaluate one run"),
    "sweep": ("ablate.sweep", "an ablation grid on a process pool or on Ray"),
    "collect": ("ablate.data", "expert data collection into shards"),
    "train": ("ablate.train", "train a model on a collected dataset"),
    "evaluate": ("ablate.evaluate", "closed-loop evaluation of a checkpoint or the expert"),
    "table": ("ablate.tables", "LaTeX / Markdown Tables I and II from results"),
    "plot": ("ablate.plots", "infraction and score plots from results"),
    "list": ("ablate.listing", "registered fusions with defaults and parameter counts"),
    "render": ("ablate.render", "camera, LiDAR BEV and map of a route as PNG/GIF"),
    "bench": ("ablate.perf", "speed benchmarks: model, env, sensors"),
    "config": ("ablate.listing_config", "print every config field with its default and help"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ablate", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        # Only the chosen subcommand's module is imported to add its flags.
        if argv and argv[0] == name:
            importlib.import_module(module).add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    try:
        return int(importlib.import_module(args._module).main(args) or 0)
    except ConfigError as e:
        print(f"ablate {args.command}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and closed early
        sys.stdout = open(os.devnull, "w")
        return 0
    except KeyboardInterrupt:
        print(f"\nablate {args.command}: interrupted; finished stages are kept, rerun to resume",
              file=sys.stderr)
        return 130
