"""When things happen in a logged episode: the arms' pending events and the /tf ticks.

:class:`Timeline` holds what the recorder has scheduled (an action's arrival, failure, end, a
recorded sample, a snap-back) in a heap, and the ticks at ``rate_hz`` of simulated time, and
hands them out in time order up to an instant. It decides nothing about what each one writes
(:mod:`marl_harvest.logging.recorder` does), only their order, and it skips the ticks while
nothing moves.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterator

#: Event and time checks use the validator's tolerance.
TOL = 1e-9
#: The kind :meth:`Timeline.due` gives a tick (arm ``-1``), and a tick that is a keyframe.
TICK, KEYFRAME = "tick", "keyframe"


class Timeline:
    """Events ``(time, kind, arm)`` and ticks ``i / rate_hz``, every ``key_every``-th a keyframe.

    ``moving(t)`` says whether any arm is in modelled motion at ``t`` (a tick that is not a
    keyframe is skipped otherwise). Tick 0 is the opening keyframe, which the recorder writes
    itself, so the first tick handed out is tick 1.
    """

    def __init__(self, rate_hz: float, key_every: int, moving: Callable[[float], bool]) -> None:
        self.rate_hz = float(rate_hz)
        self.key_every = max(1, int(key_every))
        self._moving = moving
        self._heap: list[tuple[float, int, str, int]] = []  # (time, seq, kind, arm)
        self._seq = 0  # ties in time keep the order they were pushed in
        self.tick = 1  # index of the next tick

    def push(self, t: float, kind: str, arm: int) -> None:
        heapq.heappush(self._heap, (t, self._seq, kind, arm))
        self._seq += 1

    def due(self, t: float) -> Iterator[tuple[str, float, int]]:
        """``(kind, time, arm)`` of every event at or before ``t`` and every tick before ``t``,
        in time order (an event first at a tie), events pushed meanwhile included; a tick is
        ``(TICK or KEYFRAME, time, -1)``.

        Events within the validator's tolerance after ``t`` count as at ``t``: the simulator
        lets an arm decide at an instant its action ends up to rounding (``TIE_RTOL``).
        """
        heap = self._heap
        until = t + TOL * max(1.0, abs(t))
        while True:
            te = heap[0][0] if heap else math.inf
            i = self.tick
            tt = i / self.rate_hz
            tick_due = tt < t
            if te <= until and (te <= tt or not tick_due):
                _, _, kind, k = heapq.heappop(heap)
                yield kind, te, k
            elif tick_due:
                key = self.key_every
                if i % key and not self._moving(tt):
                    # Nothing moves until the next decision (only decisions start motion):
                    # skip to the next keyframe, or towards the first tick not before t.
                    self.tick = min((i // key + 1) * key, max(i + 1, math.floor(t * self.rate_hz)))
                    continue
                self.tick = i + 1
                yield (TICK if i % key else KEYFRAME), tt, -1
            else:
                return
