"""`ablate config`: every config field with its value at a preset and its help line."""

from ablate import config


def add_arguments(p):
    config.add_config_arguments(p)


def main(args):
    print("\n".join(config.describe(config.from_args(args))))
    return 0
