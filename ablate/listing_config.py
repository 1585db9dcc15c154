"""`ablate config`: every config field with its value at a preset and its help line."""

from ablate import config


def add_arguments(p):
    config.add_config_arguments(p)


def main(args):
    cfg = config.from_args(args)
    print("\n".join(config.describe()) if args.preset == "quick" and not args.overrides
          else "\n".join(_lines(cfg)))
    return 0


def _lines(cfg):
    import json
    return json.dumps(config.to_dict(cfg), indent=2).splitlines()
