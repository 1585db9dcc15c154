"""Batched closed-loop evaluation: several routes driven in lockstep in one process.

A fixed number of slots each hold one live route (its own DrivingEnv with its own sensors and
its own ModelAgent: PID controller, creep state, last prediction). Every control step the
observations of the routes whose agent is due a network run (`ModelAgent.due()`; with
`agent.model_every` = n the routes may be at different phases) go through one batched forward,
then every live route takes its step. A route that ends gives its slot to the next job.

Each route's record is what `ablate.evaluate.run_route` records for it, except for float
rounding: a batched forward sums in another order than a batch of 1, so a trajectory may drift
apart after many steps. With one slot the records are identical to the one-route path.
"""

from __future__ import annotations

import sys
import time
import traceback

from ablate.agent import ModelAgent, predict_batch


class Slot:
    """One live route: its job, env, agent, last observation and step count."""

    def __init__(self, job, agent):
        self.job, self.agent = job, agent
        self.env, self.obs, self.steps, self.t0 = None, None, 0, time.time()

    @property
    def route(self):
        return self.job[0]

    @property
    def repeat(self) -> int:
        return int(self.job[1])


class LockstepDriver:
    """Drives (route, repeat) jobs `batch` at a time with one batched forward per control step.

    `agents`: one ModelAgent per slot, all on the same model. `note(record)` is called as each
    route ends (in the order they end). `max_steps` as in run_route."""

    def __init__(self, cfg, agents: list, note, max_steps: int | None = None):
        if not agents or not all(isinstance(getattr(a, "agent", a), ModelAgent) for a in agents):
            raise TypeError("LockstepDriver needs one ModelAgent per slot")
        self.cfg, self.note, self.max_steps = cfg, note, max_steps
        self.model, self.device = agents[0].model, agents[0].device
        self.free = list(agents)
        self.live: list[Slot] = []
        self.forward_sizes: list[int] = []      # batch size of every forward (tests, the bench)

    def run(self, jobs) -> None:
        """jobs: an iterable of (route, repeat), read as slots free up (a queue may feed it)."""
        pending = iter(jobs)
        self._fill(pending)
        while self.live:
            self._step_all()
            self._fill(pending)

    # ------------------------------------------------------------------ slots
    def _fill(self, pending) -> None:
        """Start pending jobs in the free slots (a job that fails to start is recorded at once)."""
        while self.free:
            job = next(pending, None)
            if job is None:
                return
            slot = Slot(job, self.free.pop())
            if self._start(slot):
                self.live.append(slot)

    def _start(self, slot: Slot) -> bool:
        from ablate.sim.env import DrivingEnv
        seed = int(self.cfg.eval.seed) + slot.repeat
        try:
            slot.env = DrivingEnv(slot.route, self.cfg, sensors=True, seed=seed)
            slot.obs, _ = slot.env.reset(seed=seed)
            slot.agent.reset(slot.env)
        except Exception as e:   # noqa: BLE001 - a route that cannot start is recorded, the rest continue
            self._fail(slot, e)
            return False
        return True

    def _finish(self, slot: Slot, rec) -> None:
        if slot.env is not None:
            try:
                slot.env.close()
            except Exception:   # noqa: BLE001 - closing a broken env must not hide its record
                pass
        rec.repeat = slot.repeat
        self.free.append(slot.agent)
        self.note(rec)

    def _fail(self, slot: Slot, exc: BaseException) -> None:
        from ablate.sim.scoring import agent_error_record
        traceback.print_exc(file=sys.stderr)
        self._finish(slot, agent_error_record(slot.route, exc, time.time() - slot.t0))

    # ------------------------------------------------------------------ one control step
    def _step_all(self) -> None:
        plans = self._forward([s for s in self.live if s.agent.due()])
        still = []
        for slot in self.live:
            try:
                rec = self._step(slot, plans.get(id(slot)))
            except Exception as e:   # noqa: BLE001 - a crashing route is recorded, the rest continue
                self._fail(slot, e)
                continue
            if rec is None:
                still.append(slot)
            else:
                self._finish(slot, rec)
        self.live = still

    def _forward(self, due: list) -> dict:
        """id(slot) -> plan (`predict_batch`) for the due slots, from one forward of batch len(due).
        If the batched forward raises, each route runs its own (so the error lands on the
        route that causes it, as in the one-route path)."""
        if not due:
            return {}
        try:
            seen = [getattr(s.agent, "observe", lambda o: o)(s.obs) for s in due]   # corrupted, if so
            plans = predict_batch(self.model, seen, self.device)                   # B plans
            by_slot = {id(s): p for s, p in zip(due, plans, strict=True)}
        except Exception:   # noqa: BLE001 - resolved per route in act()
            return {}
        self.forward_sizes.append(len(due))
        return by_slot

    def _step(self, slot: Slot, plan):
        """Act and step one route; its RouteRecord when the route ends, else None."""
        action = slot.agent.act(slot.obs, plan)
        slot.env.set_sensors(slot.agent.needs_sensors_next())
        slot.obs, _, terminated, truncated, info = slot.env.step(action)
        slot.steps += 1
        if terminated or truncated:
            if info.get("record") is None:
                raise RuntimeError("the env ended the route without an info['record']")
            return info["record"]
        if self.max_steps is not None and slot.steps >= self.max_steps:
            raise RuntimeError(f"route did not end within {self.max_steps} steps")
        return None


def drive_batched(cfg, agents: list, jobs, note, max_steps: int | None = None) -> list[int]:
    """Drive `jobs` with len(agents) routes at once; returns the forward batch sizes."""
    driver = LockstepDriver(cfg, agents, note, max_steps)
    driver.run(jobs)
    return driver.forward_sizes
