"""`ablate collect`: expert data (`ablate.data`) or, with --from-run, on-policy data
(`ablate.onpolicy`); the command lives apart from both so neither imports the other's CLI."""

from __future__ import annotations

import sys
import time

from ablate import config as C
from ablate import data, onpolicy
from ablate.dataset import DataError, load_manifest


def add_arguments(p) -> None:
    C.add_config_arguments(p)
    p.add_argument("--workers", type=int, default=None,
                   help="parallel collection workers (default: data.workers)")
    p.add_argument("--data-dir", default=None, help="root of the cached datasets (default: data.data_dir)")
    p.add_argument("--verify", action="store_true",
                   help="check every shard's checksum of an existing dataset and "
                        "re-collect the routes whose shards are missing or corrupt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--from-run", default=None, metavar="RUN",
                   help="on-policy data instead: RUN's model drives its training routes, the expert "
                        "labels the states it visits (ablate/onpolicy.py); prints the data.extra to "
                        "train with")


def main(args) -> int:
    if args.from_run:
        return onpolicy.main(args)
    extra = {"data": {"data_dir": args.data_dir}} if args.data_dir else {}
    cfg = C.from_args(args, **extra)
    t0 = time.time()
    try:
        root = data.collect(cfg, progress=not args.no_progress, workers=args.workers, verify=args.verify)
        man = load_manifest(root)
    except DataError as e:
        print(f"ablate collect: error: {e}", file=sys.stderr)
        return 1
    print(f"dataset {root}: {man['n_frames']} frames, {len(man['shards'])} shards, "
          f"{len(man['routes'])} routes ({time.time() - t0:.1f} s)")
    return 0
