"""`ablate bench model|train|env|sensors`: speed benchmarks, each in its own module here.

Every benchmark measures its candidates side by side in one process and reports medians and
ratios, because these machines are noisy; none of them is a unit test.
"""

import importlib
import os

BENCHES = {
    "model": "ablate.perf.model",
    "train": "ablate.perf.train",
    "env": "ablate.perf.env",
    "sensors": "ablate.perf.sensors",
    "eval": "ablate.perf.eval",
}


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (rounded), recorded with every measurement."""
    return [round(x, 2) for x in os.getloadavg()]


def add_arguments(p):
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, module in BENCHES.items():
        bp = sub.add_parser(name, help=f"{name} speed benchmark")
        importlib.import_module(module).add_arguments(bp)
        bp.set_defaults(_bench=module)


def main(args):
    return importlib.import_module(args._bench).main(args)
