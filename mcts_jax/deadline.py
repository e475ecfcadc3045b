"""A wall-clock deadline a jitted loop can read: the step gate of ``plan_with_budget``.

XLA has no clock, so a search under a time budget asks the host before each search step, from
inside its ``lax.while_loop``, through ``jax.experimental.io_callback``: ``may_start(ticket)``
answers whether the longest step of this deadline so far would still end by it. The whole
budgeted phase is then one jitted call instead of one call per step (each call of the search
program costs milliseconds on a GPU beside its steps).

A deadline is opened on the host (``DEADLINES.until``), which gives it a ticket (an int32 the
jitted code carries); the callback looks the ticket up, so several planners (threads) can run
budgeted searches at once.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import threading
import time
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import io_callback


@dataclasses.dataclass
class _Deadline:
    until: float                       # [s] on ``clock``
    clock: Callable[[], float]
    last: float | None = None          # [s] when the gate was last asked
    longest: float = 0.0               # [s] longest interval between two asks (one step)


class Deadlines:
    """The open deadlines, by ticket (thread-safe)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._open: dict[int, _Deadline] = {}
        self._tickets = itertools.count()

    @contextlib.contextmanager
    def until(self, until: float, clock: Callable[[], float] = time.perf_counter
              ) -> Iterator[int]:
        """Opens a deadline at time ``until`` [s] of ``clock`` for the ``with`` block and
        yields its ticket (a non-negative int below 2**31)."""
        with self._lock:
            ticket = next(self._tickets) % 2**31
            self._open[ticket] = _Deadline(until, clock)
        try:
            yield ticket
        finally:
            with self._lock:
                del self._open[ticket]

    def may_start(self, ticket: np.ndarray) -> np.ndarray:
        """Host side of the gate: [] bool, whether a step started now, lasting as long as the
        longest interval between two asks so far, would end by the deadline (the first ask:
        whether the deadline is still ahead). False for a ticket that is not open."""
        with self._lock:
            deadline = self._open.get(int(ticket))
        if deadline is None:
            return np.asarray(False)
        now = deadline.clock()
        if deadline.last is not None:
            deadline.longest = max(deadline.longest, now - deadline.last)
        deadline.last = now
        return np.asarray(now + deadline.longest <= deadline.until)


DEADLINES = Deadlines()


def may_start(ticket: jax.Array) -> jax.Array:
    """[] bool (jittable): ``DEADLINES.may_start`` asked from inside a jitted loop; ``ticket``
    [] int32 from ``DEADLINES.until``."""
    return io_callback(DEADLINES.may_start, jax.ShapeDtypeStruct((), jnp.bool_), ticket)
