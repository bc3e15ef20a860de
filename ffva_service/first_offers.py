"""When a head is offered the first memories of a strategy change: the policy that `ffva simulate --twin`
and the controller service (`ffva controller --twin`) share, so that lockstep gives simulate's figures.

A source (the twin of the rig, ffva_service.tools.twin) predicts, for a strategy about to come into
force, the memories of the ramp shapes the valves have not learned and the dwell levels of its events
(HeadController.offer_first_memories). Its work has two parts: learning strategies on the twin
(seconds: it depends on the strategies and the speed only, so it can be done ahead) and calibrating
the result to the valves' own memories (about a millisecond, from the state of the head at the time).

The policy, called at the start of every cycle:

- a change scheduled for a later cycle than the next: the source is asked to get ready for it
  (`prefetch`: the twin's runs of the new strategy and of the one in force before it, at today's speed);
- a change that starts with the next cycle is due: its offer is made now, from the head's state at the
  start of this cycle, if the source is ready. Otherwise it waits in `late`: whoever owns the head may
  wait for the source (`wait_late`, with the head untouched: a lockstep plant waits for its command) and
  then `poll(..., waited=True)` gives the offer it would have made on time; or `poll` makes it as soon as
  the source is ready, from the head's state then (counted `first_offers_late`).
  Offers accumulate over the changes (an offer replaces the earlier one on the head, so each carries
  the earlier ones' memories and levels too); a change that brings no shape the valves have not
  learned is offered what has been offered before.

The offer is skipped (`first_offers_skipped`) when the head's design models are no longer those the
source learns with (new models swapped in), or when it is still late LATE_LIMIT_CYCLES cycles after its
change; and refused by the head (`first_offers_refused`, the valves
start as without it) when it finds an offered memory implausible for its models. Pure and
deterministic given the source's answers; no clock is read but by wait_late.
"""
from __future__ import annotations

import json
import math
import time
from typing import Protocol

from ffva_service.controller import HeadController
from ffva_service.strategy import Strategy

MAX_RECORDS = 256  # the offers a long run keeps the record of (the newest)
LATE_LIMIT_CYCLES = 8  # a late offer not made this many cycles after its change is given up (the
# valves have learned its shapes by then; a twin run that failed never gets ready)


class FirstMemorySource(Protocol):
    """What predicts first memories (ffva_service.tools.twin.RigTwin in process, TwinWorker in a process
    of its own)."""

    models: dict  # the design models it learns with, per valve

    def prefetch(self, strategy: Strategy, in_force: Strategy, rpm: float) -> None:
        """Start what first_memories will need for `strategy` after `in_force` at `rpm`; returns at once."""

    def ready(self, strategy: Strategy, in_force: Strategy, rpm: float) -> bool:
        """Whether first_memories answers these now, without waiting for work under way elsewhere."""

    def wait(self, strategy: Strategy, in_force: Strategy, rpm: float, timeout_s: float) -> bool:
        """ready(), waiting up to timeout_s for it."""

    def first_memories(self, strategy: Strategy, own, rpm: float, *, in_force: Strategy, own_integrators):
        """An object with .items ((MemoryKey, per-mm memory), ...), .integrators (((valve, event index,
        lift_mm), mm), ...) and .calibrations (each with .to_dict())."""


class FirstOffers:
    """The offers of one head (see the module docstring). records: one dict per offer made or refused
    (cycle, change_cycle, late, memories, refused, lift_integrators_mm, calibrations)."""

    def __init__(self, source: FirstMemorySource):
        self.source = source
        self.offered: dict = {}
        self.offered_levels: dict = {}
        self.records: list[dict] = []
        # due, the source was not ready: (change cycle, strategy, strategy in force before, rpm)
        self.late: list[tuple[int, Strategy, Strategy, float]] = []
        self.fresh = False  # an offer fell due and went in `late` since the last wait_late
        self._done: set[tuple[int, str]] = set()  # (change cycle, strategy) offered, late or skipped
        self.counts = {"first_offers": 0, "first_offers_late": 0, "first_offers_refused": 0,
                       "first_offers_skipped": 0}

    def at_cycle_start(self, controller: HeadController, cycle: int) -> None:
        """The start of `cycle`: the due changes offered (or put in `late`), the later ones prefetched.
        Never waits for the source."""
        self._done = {d for d in self._done if d[0] > cycle}
        for change_cycle, strategy in controller.scheduled_changes:
            done_key = (change_cycle, json.dumps(strategy.to_dict(), sort_keys=True))
            if done_key in self._done:
                continue
            in_force = controller.strategy_for_cycle(change_cycle - 1)
            rpm = controller.rpm_estimate
            if not self._wanted(controller, strategy):
                if change_cycle - 1 <= cycle:
                    self._done.add(done_key)
                    self._offer(controller, cycle, change_cycle, strategy, in_force, rpm, late=False, found=None)
                continue
            if not math.isfinite(rpm) or rpm <= 0.0:
                continue  # the crank is not tracked yet: no speed to learn at
            if change_cycle - 1 > cycle:
                self.source.prefetch(strategy, in_force, rpm)
                continue
            self._done.add(done_key)
            if self.source.ready(strategy, in_force, rpm):
                self._offer(controller, cycle, change_cycle, strategy, in_force, rpm, late=False)
            else:
                self.source.prefetch(strategy, in_force, rpm)
                self.late.append((change_cycle, strategy, in_force, rpm))
                self.fresh = True

    def wait_late(self, timeout_s: float) -> bool:
        """Wait up to timeout_s (in all) for the source to be ready for every late offer; whether it is.
        Touches no head: the owner may let go of it meanwhile."""
        deadline = time.monotonic() + timeout_s
        self.fresh = False
        return all(self.source.wait(strategy, in_force, rpm, max(0.0, deadline - time.monotonic()))
                   for _, strategy, in_force, rpm in self.late)

    def poll(self, controller: HeadController, cycle: int, *, waited: bool = False) -> None:
        """The late offers whose source is ready now, made (cheap when none is late). waited: the head has
        not been stepped since they fell due (wait_late): each is the offer made on time, with its
        record's cycle; else each is late (counted), from the head's state now."""
        still = []
        for change_cycle, strategy, in_force, rpm in self.late:
            if cycle > change_cycle + LATE_LIMIT_CYCLES:
                self._skip(cycle, change_cycle, True,
                           f"the twin was not ready within {LATE_LIMIT_CYCLES} cycles of the change")
            elif self.source.ready(strategy, in_force, rpm):
                if not waited:
                    self.counts["first_offers_late"] += 1
                self._offer(controller, cycle, change_cycle, strategy, in_force, rpm, late=not waited)
            else:
                still.append((change_cycle, strategy, in_force, rpm))
        self.late = still

    def _wanted(self, controller: HeadController, strategy: Strategy) -> bool:
        return any(controller.memory.get(k) is None for k in controller.memory_keys(strategy))

    def _offer(self, controller: HeadController, cycle: int, change_cycle: int, strategy: Strategy,
               in_force: Strategy, rpm: float, *, late: bool, found="ask") -> None:
        if any(controller.models[v] is not m for v, m in self.source.models.items()):
            self._skip(cycle, change_cycle, late, "the head's design models are not those the twin learns with")
            return
        if found == "ask":
            found = self.source.first_memories(strategy, controller.memory.items(), rpm,
                                               in_force=in_force, own_integrators=controller.lift_integrators_mm())
        items = () if found is None else found.items
        levels = () if found is None else found.integrators
        refused = None
        try:
            controller.offer_first_memories(list({**self.offered, **dict(items)}.items()),
                                            {**self.offered_levels, **dict(levels)})
            self.offered.update(items)
            self.offered_levels.update(levels)
            self.counts["first_offers"] += 1
        except ValueError as exc:  # implausible for the models: the valves start as without the twin
            refused = str(exc)
            self.counts["first_offers_refused"] += 1
        self._record({"cycle": cycle, "change_cycle": change_cycle, "late": late,
                      "memories": [k.text() for k, _ in items], "refused": refused,
                      "lift_integrators_mm": [[v, i, lift, x] for (v, i, lift), x in levels],
                      "calibrations": [] if found is None else [c.to_dict() for c in found.calibrations]})

    def _skip(self, cycle: int, change_cycle: int, late: bool, why: str) -> None:
        self.counts["first_offers_skipped"] += 1
        self._record({"cycle": cycle, "change_cycle": change_cycle, "late": late, "memories": [],
                      "refused": f"skipped: {why}", "lift_integrators_mm": [], "calibrations": []})

    def _record(self, record: dict) -> None:
        self.records.append(record)
        del self.records[:-MAX_RECORDS]
