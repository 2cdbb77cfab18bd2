"""An experiment plan: plain data that any driver can execute.

A plan fixes everything a run needs, sample by sample at ``Ts``: the discrete
controller and its initial state, the reference, the feedforward, the
disturbance, the jitter, the pre-compensation, the delay, the initial state
and the safety limits.  Nothing in a plan depends on which driver runs it.

Signal chain at sample ``k`` (all drivers, see docs/protocol.md)::

    y[k]   = measured load position                              [m]
    u_c[k] = C xc[k] + D [r[k], y[k]];  xc[k+1] = A xc[k] + B [r[k], y[k]]
    u[k]   = clip(u_bias + u_gain (u_c[k] + u_ff[k]) + jitter(k Ts), u_min, u_max)   [V]
    plant input = clip(u[k - n_d] + d[k], u_min, u_max)          [V]

with ``u[k - n_d] = u_hold`` for ``k < n_d``.

:data:`PLAN_FIELDS` is the one table of the plan's fields (name, kind, dtype,
unit, meaning, check, whether LOAD carries it).  It is not written out: each
field of :class:`ExperimentPlan` and :class:`Limits` carries its row as dataclass
metadata, and the derived properties theirs in :data:`DERIVED_FIELDS`.
:meth:`ExperimentPlan.describe`, :meth:`~ExperimentPlan.from_description`, the
JSON form and the rig protocol's LOAD message (:mod:`twomass.drivers.rig.protocol`)
are derived from the table, so a new plan field is one declaration in the class
(plus the code that uses it).
"""

from __future__ import annotations

import dataclasses
import json
import operator
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ..design.controller import DiscreteController

__all__ = ["DERIVED_FIELDS", "PLAN_FIELDS", "ExperimentPlan", "Limits", "PlanField", "check_problems", "plan_key"]

FieldKind = Literal["str", "int", "scalar", "array", "controller", "mapping"]


@dataclass(frozen=True)
class PlanField:
    """One row of :data:`PLAN_FIELDS`: a field of :class:`ExperimentPlan`.

    Attributes
    ----------
    name : str
        Attribute of the plan (of its :class:`Limits` for ``group="limits"``).
    kind : {"str", "int", "scalar", "array", "controller", "mapping"}
        ``str``, ``int``, ``scalar`` (float), ``array`` (floats, see ``size``),
        ``controller`` (:class:`DiscreteController` or ``None``), ``mapping`` (a JSON-ready dict).
    unit : str
        Physical unit, ``"-"`` for none.
    doc : str
        What it means.
    dtype : str
        numpy dtype it is carried as (arrays, and the rig protocol's LOAD); floats default to ``"<f8"``.
    size : int or str
        Length of an array: a number (held as a tuple), ``"nc"`` (the controller order) or
        ``"N"`` (one value per sample); both of the latter are held as 1-D ``ndarray``.
    check : str
        What a runnable plan satisfies, as ``"OP BOUND"`` with OP one of ``<, <=, >, >=`` and
        BOUND a number or another field (``"> 0"``, ``"< u_max_V"``); a LOAD failing it is refused.
        Every float must also be finite.
    wire : bool
        The rig protocol's LOAD carries it (protocol v1 fixes which; a field it does not
        carry stays with the host, and the target sets its own value).
    key : str
        Its key in :meth:`ExperimentPlan.describe` / :meth:`~ExperimentPlan.to_json` when not ``name``.
    group : str
        ``"limits"``: a member of ``plan.limits``, described nested under that key.
    derived : bool
        A property computed from other fields (described and sent, not a constructor argument).
    optional : bool
        An older description may lack it; it then reads as empty.
    """

    name: str
    kind: FieldKind
    unit: str
    doc: str
    dtype: str = ""
    size: int | str = 0
    check: str = ""
    wire: bool = True
    key: str = ""
    group: str = ""
    derived: bool = False
    optional: bool = False

    def __post_init__(self) -> None:
        if not self.dtype and self.kind in ("scalar", "array"):
            object.__setattr__(self, "dtype", "<f8")
        if self.kind == "int" and not self.dtype:
            raise TypeError(f"plan field {self.name}: an int needs its dtype")

    @property
    def json_key(self) -> str:
        """Its key in the description (and the JSON form)."""
        return self.key or self.name

    @property
    def described(self) -> bool:
        """In :meth:`ExperimentPlan.describe` (per-sample arrays and the controller are not: see ``to_json``)."""
        return self.kind != "controller" and self.size != "N"

    def value(self, plan: ExperimentPlan) -> Any:
        """This field of ``plan``."""
        return getattr(getattr(plan, self.group) if self.group else plan, self.name)

    def coerce(self, v: Any) -> Any:
        """``v`` as this field holds it (``float``, ``int``, ``str``, tuple or float64 ``ndarray``, ``dict``).

        Raises ``TypeError`` or ``ValueError`` if ``v`` does not convert.
        """
        if self.kind == "array":
            if isinstance(self.size, int):
                return tuple(float(x) for x in v)
            return np.ascontiguousarray(v, dtype=float)
        conv: dict[str, Callable[[Any], Any]] = {"str": str, "int": int, "scalar": float, "mapping": dict}
        return conv[self.kind](v) if self.kind in conv else v

    def to_jsonable(self, v: Any) -> Any:
        """``v`` (a value of this field) for JSON."""
        if self.kind == "controller":
            return None if v is None else v.to_dict()
        if self.kind == "array":
            return v.tolist() if isinstance(v, np.ndarray) else list(v)
        return v

    def from_jsonable(self, v: Any) -> Any:
        """Inverse of :meth:`to_jsonable` (up to :meth:`coerce`)."""
        if self.kind == "controller":
            return None if v is None else DiscreteController.from_dict(v)
        return v


_ROW = "twomass.plan_field"
_GROUP = "twomass.plan_group"


def _row(kind: FieldKind, unit: str, doc: str, **attrs: Any) -> dict[str, Any]:
    """The metadata of a plan's dataclass field: its row of :data:`PLAN_FIELDS` but the name (the field's own)."""
    return {_ROW: {"kind": kind, "unit": unit, "doc": doc, **attrs}}


def _group(cls: type) -> dict[str, Any]:
    """The metadata of a plan's dataclass field that holds a group: dataclass ``cls``, whose fields are the rows."""
    return {_GROUP: cls}


@dataclass(frozen=True)
class Limits:
    """Safety limits enforced by the driver / target (in :data:`PLAN_FIELDS`: group ``"limits"``).

    Lower bounds are named ``*_min_*``, upper bounds ``*_max_*``.
    """

    u_min_V: float = field(metadata=_row("scalar", "V", "lowest command", check="< u_max_V"))
    u_max_V: float = field(metadata=_row("scalar", "V", "highest command"))
    y_min_m: float = field(metadata=_row("scalar", "m", "stroke watchdog: lowest measured load position", check="< y_max_m"))
    y_max_m: float = field(metadata=_row("scalar", "m", "stroke watchdog: highest measured load position"))

    def to_dict(self) -> dict[str, float]:
        """``{name: value}`` in declaration order [V, m]."""
        return dataclasses.asdict(self)

    @classmethod
    def of(cls, obj: Any) -> Limits:
        """The limits held by ``obj``'s attributes of the same names (a config's ``[rig]``, a LOAD)."""
        return cls(**{f.name: getattr(obj, f.name) for f in dataclasses.fields(cls)})

    def intersect(self, other: Limits) -> Limits:
        """The tighter of both: each lower bound the larger, each upper bound the smaller."""
        return Limits(**{f.name: (max if "_min_" in f.name else min)(getattr(self, f.name), getattr(other, f.name))
                         for f in dataclasses.fields(self)})

    def problems(self) -> list[str]:
        """The table's checks these limits fail (e.g. ``"u_min_V must be < u_max_V"``); empty: consistent."""
        return check_problems(self.to_dict(), (f for f in PLAN_FIELDS if f.group == "limits"))

    def violation(self, u_V: np.ndarray, y_m: np.ndarray, k0: int = 0) -> str | None:
        """The first recorded sample these limits forbid, as a one-line reason; None if all are allowed.

        A command [V] must be finite and inside ``[u_min_V, u_max_V]`` (the limits
        clamp it); a measurement [m] must be finite and inside ``[y_min_m, y_max_m]``
        (the stroke watchdog ends the run at the first one outside).  The one check
        of recorded samples, shared by the drivers' hosts and ``archive import``.

        Parameters
        ----------
        u_V : numpy.ndarray
            Commands of samples ``k0, k0 + 1, ...`` [V].
        y_m : numpy.ndarray
            Measured load positions of the same samples [m].
        k0 : int
            Index of the first sample (for the reason).

        Returns
        -------
        str or None
            E.g. ``"u = 50 V at sample 1234 is outside [0, 10] V"``.
        """
        for name, v, lo, hi, unit in (("u", u_V, self.u_min_V, self.u_max_V, "V"), ("y", y_m, self.y_min_m, self.y_max_m, "m")):
            a = np.asarray(v, dtype=float)
            with np.errstate(invalid="ignore"):
                ok = (a >= lo) & (a <= hi)  # False for NaN
            if not ok.all():
                i = int(np.argmin(ok))
                what = "is not finite" if not np.isfinite(a[i]) else f"is outside [{lo:g}, {hi:g}] {unit}"
                return f"{name} = {a[i]:g} {unit} at sample {k0 + i} {what}"
        return None


def plan_key(protocol: str, controller: str, delay_factor: float, repetition: int, seed: int) -> str:
    """What identifies an experiment: ``tracking/fo/1.1/2/2`` (the archive's ``plan_key``; resume and claims go by it)."""
    return f"{protocol}/{controller}/{delay_factor:g}/{repetition}/{seed}"


@dataclass(frozen=True, eq=False)
class ExperimentPlan:
    """One run, fully specified: each field with its row of :data:`PLAN_FIELDS` (unit, meaning, check).

    The fields are declared in the order of :meth:`describe`; the controller and the per-sample
    signals, which only :meth:`to_json` adds, stand before the fields with defaults.  Construct
    plans with keywords (:meth:`from_values` converts and fills in).
    """

    protocol: str = field(metadata=_row(
        "str", "-", '"tracking", "disturbance", "identify-ku", "identify-eigen" or "identify-gain"', wire=False))
    controller_name: str = field(metadata=_row("str", "-", '"fo", "hinf" or "none" (open loop)', key="controller", wire=False))
    delay_factor: float = field(metadata=_row("scalar", "-", "tau / tau_n", wire=False))
    tau_s: float = field(metadata=_row("scalar", "s", "input delay; realised as delay_samples"))
    Ts_s: float = field(metadata=_row("scalar", "s", "sample time", check="> 0"))
    u_bias_V: float = field(metadata=_row("scalar", "V", "pre-compensation bias: command = u_bias + u_gain (u_c + u_ff) (+ jitter)"))
    u_gain: float = field(metadata=_row("scalar", "-", "pre-compensation gain"))
    u_hold_V: float = field(metadata=_row("scalar", "V", "command assumed before the start (fills the delay line)"))
    jitter_amplitude_V: float = field(metadata=_row("scalar", "V", "square-wave jitter amplitude (0: off)", check=">= 0"))
    jitter_freq_rad_s: float = field(metadata=_row("scalar", "rad/s", "jitter frequency", check=">= 0"))
    jitter_phase_rad: float = field(metadata=_row("scalar", "rad", "jitter phase"))
    x0: tuple[float, float, float, float] = field(metadata=_row(
        "array", "m, m/s, m, m/s", "initial plant state [x1, x1', x3, x3'] of a simulated rig", size=4))
    limits: Limits = field(metadata=_group(Limits))
    eval_start_s: float = field(metadata=_row("scalar", "s", "start of the evaluation window", wire=False))
    eval_stop_s: float = field(metadata=_row("scalar", "s", "end of the evaluation window", wire=False))
    seed: int = field(metadata=_row("int", "-", "seed of the (simulated) sensor noise", dtype="<u8"))
    repetition: int = field(metadata=_row("int", "-", "repetition of the experiment", dtype="<i8", wire=False))
    controller_x0: np.ndarray = field(metadata=_row(
        "array", "-", "initial controller state (empty without a controller)", size="nc", optional=True))
    controller: DiscreteController | None = field(metadata=_row(
        "controller", "-", "what the target runs at Ts, inputs [r, y]; None: open loop", key="controller_matrices"))
    r_m: np.ndarray = field(metadata=_row("array", "m", "reference, one value per sample", size="N"))
    u_ff_V: np.ndarray = field(metadata=_row("array", "V", "feedforward in model volts, one value per sample", size="N"))
    d_V: np.ndarray = field(metadata=_row("array", "V", "input disturbance, one value per sample", size="N"))
    info: dict[str, Any] = field(default_factory=dict, metadata=_row(
        "mapping", "-", "what the protocol adds (JSON-ready)", wire=False, optional=True))
    loop: dict[str, Any] = field(default_factory=dict, metadata=_row(
        "mapping", "-", "the closed loop on the configured model at this plan's delay: tau_s, stable, rhp_roots, unstable_on, "
        "crossover_rad_s, phase_margin_deg, gain_margin (empty: open loop, or not predicted)", wire=False, optional=True))
    design_spec: dict[str, Any] = field(default_factory=dict, metadata=_row(
        "mapping", "-", "the controller's verdict on [design]'s specification: ok, violations "
        "(empty: open loop, or not checked)", wire=False, optional=True))

    @property
    def loop_predicted(self) -> bool:
        """:attr:`loop` holds the model's prediction for this plan's own delay (not empty, not one for another delay)."""
        tau = self.loop.get("tau_s")
        return bool(self.loop) and isinstance(tau, float) and abs(tau - self.tau_s) <= 1e-12 * max(1.0, self.tau_s)

    @property
    def predicted_unstable(self) -> bool:
        """The model predicts that this plan's closed loop is unstable (:attr:`loop`)."""
        return self.loop.get("stable") is False

    @property
    def n_samples(self) -> int:
        """Length of the plan [samples]."""
        return int(self.r_m.size)

    @property
    def delay_samples(self) -> int:
        """The delay realised to the sample, ``round(tau / Ts)`` [samples]."""
        return int(round(self.tau_s / self.Ts_s))

    @property
    def duration_s(self) -> float:
        """``n_samples Ts`` [s]."""
        return self.n_samples * self.Ts_s

    @property
    def t_s(self) -> np.ndarray:
        """Sample times ``k Ts`` [s]."""
        return np.arange(self.n_samples) * self.Ts_s

    @property
    def key(self) -> str:
        """What identifies the experiment (for resuming campaigns): :func:`plan_key`."""
        return plan_key(self.protocol, self.controller_name, self.delay_factor, self.repetition, self.seed)

    def describe(self) -> dict[str, Any]:
        """The plan's description (no per-sample arrays, no controller), JSON-ready, keys in table order.

        Returns
        -------
        dict
            ``{json_key: value}`` of every described field of :data:`PLAN_FIELDS`; a group
            (``limits``) is one nested dict.
        """
        out: dict[str, Any] = {}
        for f in PLAN_FIELDS:
            if f.described:
                v = f.to_jsonable(f.value(self))
                if f.group:
                    out.setdefault(f.group, {})[f.name] = v
                else:
                    out[f.json_key] = v
        return out

    def to_json(self) -> bytes:
        """The whole plan (arrays included) as JSON; :meth:`from_json` restores it exactly."""
        d = self.describe()
        d.update({f.json_key: f.to_jsonable(f.value(self)) for f in PLAN_FIELDS if not f.described})
        return json.dumps(d).encode()

    @classmethod
    def from_json(cls, blob: bytes | str) -> ExperimentPlan:
        """The plan :meth:`to_json` wrote.

        Raises ``KeyError``, ``TypeError`` or ``ValueError`` on an incomplete document.
        """
        d = json.loads(blob)
        rest = {f.name: f.from_jsonable(d[f.json_key]) for f in PLAN_FIELDS if not f.described}
        return cls._from_description(d, rest)

    @classmethod
    def from_description(cls, d: Mapping[str, Any], r_m: np.ndarray, u_ff_V: np.ndarray, d_V: np.ndarray,
                         controller: DiscreteController | None) -> ExperimentPlan:
        """Rebuild a plan from :meth:`describe`'s dict, the per-sample signals and the controller.

        Parameters
        ----------
        d : mapping
            What :meth:`describe` returned (derived entries such as ``n_samples`` are ignored).
        r_m, u_ff_V, d_V : ndarray
            Reference [m], feedforward [V], disturbance [V], one value per sample.
        controller : DiscreteController or None
            The controller (``None``: open loop; ``controller_x0`` is then empty).

        Raises
        ------
        KeyError, TypeError, ValueError
            On an incomplete description.
        """
        return cls._from_description(d, {"r_m": r_m, "u_ff_V": u_ff_V, "d_V": d_V, "controller": controller})

    @classmethod
    def _from_description(cls, d: Mapping[str, Any], rest: Mapping[str, Any]) -> ExperimentPlan:
        values = dict(rest)
        for f in PLAN_FIELDS:
            if f.described and not f.derived:
                src = d[f.group] if f.group else d
                if f.json_key in src or not f.optional:
                    values[f.name] = src[f.json_key]
        return cls.from_values(values)

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> ExperimentPlan:
        """A plan from one value per field of :data:`PLAN_FIELDS`, each converted by :meth:`PlanField.coerce`.

        Parameters
        ----------
        values : mapping
            Field name -> value (group members such as ``u_min_V`` flat); derived fields
            and unknown names are ignored, an absent optional field is empty, and an array of
            controller size (``controller_x0``) is empty when ``controller`` is ``None``.

        Raises
        ------
        KeyError
            A required field is missing.
        TypeError, ValueError
            A value does not convert.
        """
        args: dict[str, Any] = {}
        groups: dict[str, dict[str, Any]] = {g: {} for g in _GROUPS}
        open_loop = values["controller"] is None
        for f in PLAN_FIELDS:
            if f.derived:
                continue
            if f.size == "nc" and open_loop:
                v: Any = np.zeros(0)
            elif f.optional and f.name not in values:
                v = f.coerce({} if f.kind == "mapping" else [])
            else:
                v = f.coerce(values[f.name])
            (groups[f.group] if f.group else args)[f.name] = v
        args.update({g: _GROUPS[g](**kw) for g, kw in groups.items()})
        return cls(**args)


DERIVED_FIELDS: dict[str, PlanField] = {
    # properties of ExperimentPlan, each described (and sent) right after the field it is keyed by
    "tau_s": PlanField("delay_samples", "int", "samples", "the delay realised to the sample, round(tau / Ts)", "<u4", derived=True),
    "Ts_s": PlanField("n_samples", "int", "samples", "length of the plan (of r_m, u_ff_V, d_V)", "<u4", derived=True),
}
"""The rows of the plan's derived properties (:attr:`ExperimentPlan.delay_samples`, :attr:`~ExperimentPlan.n_samples`)."""


def _rows(cls: type, group: str = "", derived: Mapping[str, PlanField] | None = None) -> Iterator[PlanField]:
    """The rows that the fields of dataclass ``cls`` declare, in order: a group's members in its place, each
    derived row after the field it follows."""
    for f in dataclasses.fields(cls):
        if _GROUP in f.metadata:
            yield from _rows(f.metadata[_GROUP], group=f.name)
            continue
        if _ROW not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name} has no row: declare it with field(metadata=_row(...))")
        yield PlanField(f.name, **f.metadata[_ROW], group=group)
        if derived and f.name in derived:
            yield derived[f.name]


PLAN_FIELDS: tuple[PlanField, ...] = tuple(sorted(_rows(ExperimentPlan, derived=DERIVED_FIELDS), key=lambda f: not f.described))
"""The plan's fields in the order of :meth:`~ExperimentPlan.describe`, then what only :meth:`~ExperimentPlan.to_json`
adds (see :class:`PlanField`): derived from the declarations of :class:`ExperimentPlan`, :class:`Limits` and
:data:`DERIVED_FIELDS`."""

_GROUPS: dict[str, type] = {f.name: f.metadata[_GROUP] for f in dataclasses.fields(ExperimentPlan) if _GROUP in f.metadata}


_OPS: dict[str, Callable[[Any, Any], bool]] = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge}


def check_problems(values: Mapping[str, Any], fields: Iterable[PlanField] = PLAN_FIELDS) -> list[str]:
    """The checks of ``fields`` that ``values`` fail, as ``"NAME must be CHECK"`` (NaN fails every check).

    Parameters
    ----------
    values : mapping
        Field name -> value (in the field's unit); fields (or bounds) absent here are not checked.
    fields : iterable of PlanField
        Whose ``check`` to apply (default: the whole table).

    Returns
    -------
    list of str
        One text per failed check, in table order; empty if all pass.
    """
    out = []
    for f in fields:
        if not f.check or f.name not in values:
            continue
        op, _, bound = f.check.partition(" ")
        try:
            ref: Any = float(bound)
        except ValueError:
            if bound not in values:
                continue
            ref = values[bound]
        if not _OPS[op](values[f.name], ref):
            out.append(f"{f.name} must be {f.check}")
    return out
