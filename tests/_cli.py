"""`python -m ablate ...` in a subprocess, and the flags of a tiny run that takes seconds."""

import subprocess
import sys

SMALL = ["--preset", "tiny", "--set", "world.train_routes=2", "--set", "world.longest6_routes=2",
         "--set", "world.route_length_m=60", "--set", "train.threads=1", "--epochs", "1",
         "--suite", "longest6", "--workers", "1", "--no-progress"]


def ablate(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "ablate", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=600)
