"""Learning-rate schedules: `train.schedule` -> factor of the base rate at a step.

Kept apart from the trainer so the config can take its choices from here without importing it.
"""

from __future__ import annotations

import math


def cosine(step: int, total: int, epoch: int, epochs: int) -> float:
    """Per step, from 1 down to 0 at the last step."""
    return 0.5 * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


def step_decay(step: int, total: int, epoch: int, epochs: int) -> float:
    """x0.1 from 3/4 of the epochs on."""
    return 0.1 if epoch >= int(math.ceil(0.75 * epochs)) else 1.0


def constant(step: int, total: int, epoch: int, epochs: int) -> float:
    return 1.0


SCHEDULES = {"cosine": cosine, "step": step_decay, "constant": constant}


def lr_factor(schedule: str, step: int, total: int, epoch: int, epochs: int) -> float:
    return SCHEDULES[schedule](step, total, epoch, epochs)
