"""Many plans, described up front and built one at a time as they are consumed (:class:`PlanSet`).

A campaign of ``N`` repetitions names its plans at once -- their keys, what the
resume and the claims go by -- but a plan's per-sample arrays (3 x 0.84 MB for
a 21 s run) exist only while it is handed to a driver: building 900 disturbance
plans up front held 760 MB and took seconds before the first run.  What
repetitions share is computed once and shared read-only (the tracking
reference and feedforward, the zeros; :func:`twomass.experiments.protocols.zeros`),
and a disturbance's noise is drawn again from its seed when its plan is built.

A :class:`PlanSet` is a ``Sequence[ExperimentPlan]``: ``plans[i]`` builds the
plan (equal, field by field, to the one the protocol functions build at once);
:meth:`PlanSet.key` and :meth:`PlanSet.headers` answer without building any
array.  A plain list of plans becomes one with :meth:`PlanSet.of`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import overload

from .plan import ExperimentPlan, plan_key

__all__ = ["PlanRequest", "PlanSet"]


def _never_built(request: PlanRequest) -> ExperimentPlan:
    raise AssertionError(f"a set of built plans builds none ({request.key})")  # pragma: no cover


@dataclass(frozen=True)
class PlanRequest:
    """What names one plan of a protocol: the rest follows from the configuration and the controller.

    Attributes
    ----------
    protocol : str
        ``"tracking"`` or ``"disturbance"`` (or any protocol a builder knows).
    controller : str
        The controller's name (``"fo"``, ``"hinf"``).
    delay_factor : float
        ``tau / tau_n`` [-].
    repetition : int
        The repetition (1..N).
    seed : int
        Its seed (repetition i: base seed + i).
    """

    protocol: str
    controller: str
    delay_factor: float
    repetition: int
    seed: int

    @property
    def key(self) -> str:
        """The plan's key (:attr:`ExperimentPlan.key`), without building it."""
        return plan_key(self.protocol, self.controller, self.delay_factor, self.repetition, self.seed)

    @property
    def group(self) -> tuple[str, str, float]:
        """``(protocol, controller, delay_factor)``: the plans of a group differ only by repetition and seed."""
        return self.protocol, self.controller, self.delay_factor


class PlanSet(Sequence[ExperimentPlan]):
    """Plans named by :class:`PlanRequest` s, each built by ``build`` when it is taken.

    Parameters
    ----------
    requests : sequence of PlanRequest
        The plans, in order.
    build : callable
        ``build(request) -> ExperimentPlan``; pure (the same request, the same plan), and cheap next to a run.

    Notes
    -----
    ``plans[i]`` builds anew on every access (nothing is kept): hold the plan while it is used.
    """

    def __init__(self, requests: Sequence[PlanRequest], build: Callable[[PlanRequest], ExperimentPlan]) -> None:
        self._requests = tuple(requests)
        self._build = build
        self._built: list[ExperimentPlan] | None = None
        self._headers: list[ExperimentPlan] | None = None

    @classmethod
    def of(cls, plans: Sequence[ExperimentPlan]) -> PlanSet:
        """Plans built already, as a set (``plans`` itself if it is one)."""
        if isinstance(plans, PlanSet):
            return plans
        held = list(plans)
        out = cls([PlanRequest(p.protocol, p.controller_name, p.delay_factor, p.repetition, p.seed) for p in held], _never_built)
        out._built = out._headers = held
        return out

    @property
    def requests(self) -> tuple[PlanRequest, ...]:
        """What names each plan, in order."""
        return self._requests

    def __len__(self) -> int:
        return len(self._requests)

    def _get(self, i: int) -> ExperimentPlan:
        return self._built[i] if self._built is not None else self._build(self._requests[i])

    @overload
    def __getitem__(self, i: int) -> ExperimentPlan: ...

    @overload
    def __getitem__(self, i: slice) -> list[ExperimentPlan]: ...

    def __getitem__(self, i: int | slice) -> ExperimentPlan | list[ExperimentPlan]:
        if isinstance(i, slice):
            return [self._get(j) for j in range(*i.indices(len(self)))]
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"plan {i} of {n}")
        return self._get(i % n)

    def __iter__(self) -> Iterator[ExperimentPlan]:
        for i in range(len(self)):
            yield self._get(i)

    def key(self, i: int) -> str:
        """The key of plan ``i`` (:attr:`ExperimentPlan.key`), without building it."""
        return self._requests[i].key

    def keys(self) -> list[str]:
        """Every plan's key, in order."""
        return [r.key for r in self._requests]

    def headers(self) -> list[ExperimentPlan]:
        """One built plan per group (protocol, controller, delay): what the plans of a group share -- the loop
        predicted at the delay, the design's verdict, the limits -- for the checks made before anything runs."""
        if self._headers is None:
            first: dict[tuple[str, str, float], int] = {}
            for i, r in enumerate(self._requests):
                first.setdefault(r.group, i)
            self._headers = [self._get(i) for i in first.values()]
        return self._headers
