"""Giving up started work at its callers' deadlines, between steps.

A :class:`Deadline` says when the callers of B scenes give up (:func:`time.perf_counter`
instants, ``inf``: never) and holds a stop flag, a one-element numpy bool array that whoever
made the deadline sets from another thread (the service's deadline timer, at the last of the
instants). The pipeline checks it between steps: before each push of a rollout (a scene past
its deadline drops out of the later pushes), between the dynamics, the repulsion stages and the
measurement; the compiled repulsion loops read the flag before every iteration of every scene.
Work that stops raises :class:`Cancelled`: no partial result is ever returned as an answer.

Nothing here knows about transports: a deadline is plain floats and a flag.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

Flag = NDArray[np.bool_]


def new_flag() -> Flag:
    """A stop flag that is not set: a (1,) bool array, shared with the compiled loops."""
    return np.zeros(1, dtype=np.bool_)


class Cancelled(TimeoutError):  # noqa: N818 - the name the API documents
    """Every scene of the call is past its deadline (or the stop flag is set): the work
    stopped between steps and its partial result was dropped."""


@dataclass(frozen=True)
class Deadline:
    """When the callers of B scenes give up, and the stop flag of the work on them.

    Attributes:
        at: (B,) float64 :func:`time.perf_counter` instants, ``inf`` where there is none.
        flag: the (1,) bool stop flag, shared by every :meth:`select` of this deadline.
    """

    at: NDArray[np.float64]
    flag: Flag = field(default_factory=new_flag)

    @classmethod
    def of(cls, instants: Sequence[float | None]) -> Deadline:
        """A deadline from per-scene instants (None: that scene has none)."""
        at = np.array([math.inf if t is None else t for t in instants], dtype=np.float64)
        return cls(at.reshape(len(instants)))

    @property
    def latest(self) -> float:
        """The last of the instants (``inf`` when a scene has none, or there are none)."""
        return float(self.at.max()) if self.at.size else math.inf

    def stop(self) -> None:
        """Set the flag: every check after this raises :class:`Cancelled`."""
        self.flag[0] = True

    def stopped(self) -> bool:
        """The flag is set, or every scene's instant has passed (now)."""
        return bool(self.flag[0]) or bool((self.at <= time.perf_counter()).all())

    def alive(self) -> Tensor:
        """(B,) bool: the scenes whose instant has not passed (none once the flag is set)."""
        if self.flag[0]:
            return torch.zeros(self.at.shape, dtype=torch.bool)
        return torch.from_numpy(self.at > time.perf_counter())

    def check(self, where: str) -> None:
        """Raise :class:`Cancelled` (naming ``where`` the work stopped) once :meth:`stopped`."""
        if self.stopped():
            raise Cancelled(f"stopped at its deadline before {where}")

    def select(self, index: Tensor) -> Deadline:
        """The deadline of the scenes ``index`` ((K,) long or (B,) bool), the same flag."""
        return Deadline(self.at[index.numpy()], self.flag)


def check(deadline: Deadline | None, where: str) -> None:
    """:meth:`Deadline.check` where there is a deadline."""
    if deadline is not None:
        deadline.check(where)


def flag_of(deadline: Deadline | None) -> Flag:
    """The stop flag the compiled loops read (a fresh unset one where there is no deadline)."""
    return new_flag() if deadline is None else deadline.flag


__all__ = ["Cancelled", "Deadline", "Flag", "check", "flag_of", "new_flag"]
