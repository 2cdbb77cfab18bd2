"""The plan's field table (twomass.experiments.plan.PLAN_FIELDS) and what is derived from it.

The description (describe / from_description / JSON), the rig protocol's LOAD message
(layout, encode / decode, checks) and the host / target mappings (load_message /
plan_from_load) all follow the table; these tests hold them to it, bit for bit, on
real plans.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import lzma
import struct
from pathlib import Path

import numpy as np
import pytest

from twomass.config import load_config
from twomass.drivers.rig import protocol as P
from twomass.drivers.rig.client import load_message
from twomass.drivers.rig.emulator import plan_from_load
from twomass.errors import InputError
from twomass.experiments import disturbance_plan, open_loop_plan, tracking_plan
from twomass.experiments import plan as plan_module
from twomass.experiments.plan import DERIVED_FIELDS, PLAN_FIELDS, ExperimentPlan, Limits, PlanField

from .conftest import short_protocol

SHORT = short_protocol(1.0)
PLANS = ["tracking-fo", "tracking-hinf", "disturbance-hinf", "open-loop"]


@pytest.fixture(scope="module")
def short_cfg():
    return load_config(overrides=SHORT)


@pytest.fixture(scope="module")
def plans(short_cfg, ctrls):
    return {
        "tracking-fo": tracking_plan(short_cfg, ctrls["fo"], 1.0, 1, 1),
        "tracking-hinf": tracking_plan(short_cfg, ctrls["hinf"], 1.13, 2, 2**63 + 5),
        "disturbance-hinf": disturbance_plan(short_cfg, ctrls["hinf"], 1.0, 1, 3),
        "open-loop": open_loop_plan(short_cfg, np.linspace(3.0, 5.0, 5000), (0.001, 0.0, 0.001, 0.0), "identify-gain",
                                    info={"fit_start_s": 0.2}),
    }


def _bits(v):
    """A value in a form whose equality is bit-exact (floats by their bytes, -0.0 != 0.0)."""
    if isinstance(v, float):
        return ("f", struct.pack("<d", v))
    if isinstance(v, (np.ndarray, tuple)):
        a = np.asarray(v)
        return ("a", a.dtype.str, a.shape, a.tobytes())
    return (type(v).__name__, v)


def _same(f: PlanField, a, b) -> bool:
    """Field ``f`` holds the same value in both, to the bit (a controller: its matrices and Ts)."""
    if f.kind == "controller":
        if a is None or b is None:
            return a is b
        return all(_bits(getattr(a, k)) == _bits(getattr(b, k)) for k in ("A", "B", "C", "D")) and _bits(a.Ts_s) == _bits(b.Ts_s)
    return _bits(a) == _bits(b)


# --------------------------------------------------------------------------
# the table is the plan


def test_table_lists_every_plan_field_once():
    names = [f.name for f in PLAN_FIELDS]
    assert len(names) == len(set(names))
    own = {f.name for f in PLAN_FIELDS if not f.group and not f.derived} | {f.group for f in PLAN_FIELDS if f.group}
    assert own == {x.name for x in dataclasses.fields(ExperimentPlan)}
    assert [f.name for f in PLAN_FIELDS if f.group == "limits"] == [x.name for x in dataclasses.fields(Limits)]
    for f in PLAN_FIELDS:
        if f.derived:
            assert isinstance(getattr(ExperimentPlan, f.name), property), f.name
        if f.kind == "int":
            assert np.dtype(f.dtype).kind in "iu", f.name
        if f.check:
            op, _, bound = f.check.partition(" ")
            assert op in ("<", "<=", ">", ">=") and (bound in names or float(bound) == float(bound)), f.name
    # Limits.intersect tells lower from upper bounds by name
    assert all(("_min_" in x.name) != ("_max_" in x.name) for x in dataclasses.fields(Limits))



def test_the_table_is_the_declaration():
    # each row is declared once: as the metadata of its dataclass field, or (derived) in DERIVED_FIELDS after its field
    for i, f in enumerate(PLAN_FIELDS):
        if f.derived:
            assert DERIVED_FIELDS[PLAN_FIELDS[i - 1].name] is f
            continue
        declared = {x.name: x for x in dataclasses.fields(Limits if f.group else ExperimentPlan)}[f.name]
        assert declared.metadata["twomass.plan_field"]["doc"] == f.doc, f.name
    # a plan field declared without its row fails at once
    @dataclasses.dataclass
    class Bare:
        x: float

    with pytest.raises(TypeError, match=r"Bare\.x has no row"):
        list(plan_module._rows(Bare))

@pytest.mark.parametrize("which", PLANS)
def test_describe_round_trips_every_field_bit_exactly(plans, which):
    plan = plans[which]
    d = json.loads(json.dumps(plan.describe()))  # as archived in plan.json
    back = ExperimentPlan.from_description(d, plan.r_m, plan.u_ff_V, plan.d_V, plan.controller)
    via_json = ExperimentPlan.from_json(plan.to_json())
    for f in PLAN_FIELDS:
        assert _same(f, f.value(back), f.value(plan)), f.name
        assert _same(f, f.value(via_json), f.value(plan)), f.name
    # the description holds the described fields, in table order, groups nested
    keys = list(dict.fromkeys(f.group or f.json_key for f in PLAN_FIELDS if f.described))
    assert list(plan.describe()) == keys
    assert list(plan.describe()["limits"]) == [x.name for x in dataclasses.fields(Limits)]


def test_incomplete_descriptions_are_refused_and_optional_fields_may_be_missing(plans):
    plan = plans["tracking-hinf"]
    d = plan.describe()
    args = (plan.r_m, plan.u_ff_V, plan.d_V, plan.controller)
    for f in PLAN_FIELDS:
        if not f.described or f.derived:
            continue
        src = dict(d[f.group]) if f.group else dict(d)
        del src[f.json_key]
        dd = {**d, f.group: src} if f.group else src
        if f.optional:
            back = ExperimentPlan.from_description(dd, *args)
            assert np.size(f.value(back)) == 0 or f.value(back) == {}, f.name
        else:
            with pytest.raises(KeyError):
                ExperimentPlan.from_description(dd, *args)
    with pytest.raises((TypeError, ValueError)):
        ExperimentPlan.from_description({**d, "seed": "seven"}, *args)
    # an open-loop rebuild has no controller state, whatever the description says
    assert ExperimentPlan.from_description(d, plan.r_m, plan.u_ff_V, plan.d_V, None).controller_x0.size == 0


# --------------------------------------------------------------------------
# LOAD follows the table


@pytest.mark.parametrize("which", PLANS)
def test_load_carries_every_wire_field_bit_exactly(plans, short_cfg, which):
    plan = plans[which]
    msg = load_message(plan)
    payload = msg.encode()
    assert len(payload) == P.Load.size(plan.n_samples, msg.order, plan.key)
    target = plan_from_load(P.Load.decode(payload), short_cfg)
    assert target.info["label"] == plan.key
    for f in PLAN_FIELDS:
        if not f.wire:
            continue
        if f.name == "tau_s":  # the target realises the delay to the sample
            assert target.tau_s == plan.delay_samples * plan.Ts_s
            continue
        assert _same(f, f.value(target), f.value(plan)), f.name
    assert target.delay_samples == plan.delay_samples and target.n_samples == plan.n_samples


def test_a_plan_field_missing_from_load_fails():
    new = PlanField("u_offset_V", "scalar", "V", "a new plan field")
    with pytest.raises(TypeError, match="u_offset_V"):
        P.load_layout((*PLAN_FIELDS, new))
    # fine once it is declared to stay on the host
    assert P.load_layout((*PLAN_FIELDS, dataclasses.replace(new, wire=False))) == P.load_layout()
    # and a LOAD field whose plan field is gone has no description
    with pytest.raises(TypeError, match="seed"):
        P.load_layout(tuple(f for f in PLAN_FIELDS if f.name != "seed"))
    # the controller's matrices are the protocol's own fields, not names for the table to resolve
    with pytest.raises(TypeError, match=r"LOAD fields \['A'\] have no description"):
        P.load_layout(layout=["A" if isinstance(it, P.WireItem) and it.name == "A" else it for it in P.LOAD_LAYOUT])


def test_load_layout_is_the_documented_one():
    # docs/protocol.md, "LOAD": fixed part of 152 bytes, the label, then the arrays
    names = [it.name for it in P.load_layout()]
    assert names == ["n_samples", "delay_samples", "nc", "flags", "seed", "Ts_s", "tau_s", "u_bias_V", "u_gain", "u_hold_V",
                     "jitter_amplitude_V", "jitter_freq_rad_s", "jitter_phase_rad", "u_min_V", "u_max_V", "y_min_m", "y_max_m",
                     "x0", "label", "A", "B", "C", "D", "xc0", "r_m", "u_ff_V", "d_V"]
    # the message is made from the layout: its fields in wire order, nc set from xc0
    assert [x.name for x in dataclasses.fields(P.Load)] == names
    assert [x.name for x in dataclasses.fields(P.Load) if not x.init] == ["nc"]
    assert P._LOAD_FIXED.format == struct.Struct("<IIIIQ" + "d" * 16).format and P._LOAD_FIXED.size == 152
    for n, nc, label in ((1, 0, ""), (105_000, 7, "tracking/fo/1/1/1"), (3, 64, "ü")):
        assert P.Load.size(n, nc, label) == 152 + 2 + len(label.encode()) + 8 * (nc * nc + 4 * nc + 2 + 3 * n)
    msg = P.Load.zeros(5, 2, seed=2**64 - 1, Ts_s=2e-4, label="x")
    assert msg.nc == msg.order == 2 and len(msg.encode()) == P.Load.size(5, 2, "x")
    back = P.Load.decode(msg.encode())
    assert back.encode() == msg.encode() and back.seed == 2**64 - 1 and back.shape_of("B") == (2, 2) == back.B.shape


def _violate(f: PlanField, values: dict) -> dict:
    """``values`` changed so that ``f``'s check fails."""
    op, _, bound = f.check.partition(" ")
    ref = values[bound] if bound in values else float(bound)
    return {f.name: ref + 1.0 if op in ("<", "<=") else ref - 1.0 if op == ">=" else ref}


def test_load_checks_come_from_the_table(short_cfg):
    rig = short_cfg.rig
    ok = P.Load.zeros(10, 1, delay_samples=1, Ts_s=rig.Ts_s, tau_s=rig.Ts_s, u_gain=1.0, u_min_V=rig.u_min_V,
                      u_max_V=rig.u_max_V, y_min_m=rig.y_min_m, y_max_m=rig.y_max_m)
    assert ok.problems() == []
    plan_from_load(ok, short_cfg)
    checked = [f for f in PLAN_FIELDS if f.check and f.wire]
    assert {f.name for f in checked} >= {"Ts_s", "u_min_V", "y_min_m", "jitter_amplitude_V", "jitter_freq_rad_s"}
    for f in checked:
        bad = dataclasses.replace(ok, **_violate(f, ok.plan_values()))
        assert bad.problems() == [f"{f.name} must be {f.check}"], f.name
        with pytest.raises(P.ProtocolError, match=f"plan refused: {f.name} must be") as exc:
            plan_from_load(P.Load.decode(bad.encode()), short_cfg)
        assert exc.value.code == P.ErrorCode.BAD_PLAN
    # every float is checked finite, in wire order
    nan = dataclasses.replace(ok, u_gain=float("nan"), x0=np.array([0.0, np.inf, 0.0, 0.0]), d_V=np.full(10, np.nan))
    assert nan.problems() == ["u_gain is not finite", "x0 has non-finite entries", "d_V has non-finite entries"]
    assert dataclasses.replace(ok, flags=1).problems() == ["unknown LOAD flags 0x00000001"]


def test_plan_integers_out_of_their_wire_range_are_refused_on_the_host(plans):
    plan = plans["tracking-fo"]
    for seed in (-1, 2**64):
        with pytest.raises(InputError, match=r"carries seed in \[0, 2\^64\)"):
            load_message(dataclasses.replace(plan, seed=seed))
    with pytest.raises(InputError, match="controller matrices do not match its order 3"):
        load_message(dataclasses.replace(plan, controller_x0=np.zeros(3)))


# --------------------------------------------------------------------------
# golden: the bytes of real plans, recorded before the field declarations were folded into the plan
#
# Four real plans (tracking fo; tracking hinf at an odd delay, 2173 samples, with the largest seed LOAD
# carries; disturbance hinf; open loop) are stored as their to_json() in tests/data/golden-plans.jsonl.xz:
# a designed controller differs in its last bits from one machine (BLAS, SIMD) to the next, so the plans
# are fixed inputs, not rebuilt.  What the code makes of them -- the LOAD payload, to_json(), describe(),
# the plan a target rebuilds from the LOAD -- must hash to the digests recorded with the code of commit
# f9d0f37.  Rewrite the file (only on purpose: a format change) with ``python -m tests.test_plan_fields``.

GOLDEN_FILE = Path(__file__).parent / "data" / "golden-plans.jsonl.xz"
GOLDEN_OVERRIDES = {"protocol": {"tracking": {"start_s": 0.4, "horizon_s": 0.25, "transition_s": 0.2},  # stored with transition 2 s
                                 "disturbance": {"start_s": 0.4, "horizon_s": 0.4}}}
# the target that rebuilds the plans: only its Ts and limits matter (fixed here, not the defaults')
GOLDEN_TARGET = {"rig": {"Ts_s": 2e-4, "u_min_V": 0.0, "u_max_V": 10.0, "y_min_m": -0.05, "y_max_m": 0.05}}
GOLDEN = {
    "tracking-fo": {
        "load": "3b46728ddaed4f49b0a6c05d1d02cc8bab1fe0674ce0979ce3c4525c10bb7a27",
        "to_json": "21fd4873be57e2f5d2535df929447d32c05803b37dc0b5bd2859a1456f863ffd",
        "describe": "cd490e30f94d68f467e287ac1c2766cc13ef458703efdbd0e1c7893db8c7c1fd",
        "target": "8d699f1f5821047bb6164334d714b4dc6883b6af7f7ec58e9c8aae6d2f1c1319",
    },
    "tracking-hinf": {
        "load": "4e18bfc3c2b7e9a3427ff881965995fd420f9a7a9e25c9096df35bc42419265b",
        "to_json": "4cfdef73fced99bfefd0eb2adf7daacc57135c4150a31c53258fc75a73a25b1d",
        "describe": "6d38d4a610c98140c4ea45dcf4e348b189ee15fb6a23015cf01288fa83183cf4",
        "target": "99c1a7e200062b151db8f533a284c5d95da8436b4c3f0236ad5e0933a5804229",
    },
    "disturbance-hinf": {
        "load": "f08f992dcf6e39c0cab409c49e1bc58d8a6d24d85da328da83fb2f53df212d72",
        "to_json": "037c8dffa4e4a085d6f822a858491807f21a5ffaba901bc62d342f7722afedcd",
        "describe": "a81c44820cba5c89b401113b6cb695afea6800afa4f5d0dd6e811728a539fdbf",
        "target": "31383bacd1f13cfbf19e4a82a1e55ae4b83fc07a51bdc143a54edcb7cb902d45",
    },
    "open-loop": {
        "load": "86b32234e80159cc3c6abd6ea97c30ea0339b4eb20844900832f3b9f2df3ffee",
        "to_json": "cceb25010af032c85df3d3ccebdbfdcacad013d4bd937322779b9cf00d2bfef4",
        "describe": "8f8cb62da52d7ec138a89cb5f5c6facd3d7ff10faf068a99e2f80c91c9de4070",
        "target": "ca0c17cf34d0ab36885f7ae645bc5bc7861bd37ef12cba3664c64a3c98fa66f1",
    },
}


def _golden_plans() -> dict[str, ExperimentPlan]:
    """The golden plans as built by this code on this machine (what :data:`GOLDEN_FILE` holds)."""
    from twomass.design import build_controller

    cfg = load_config(overrides=GOLDEN_OVERRIDES)
    fo, hinf = build_controller(cfg, "fo"), build_controller(cfg, "hinf")
    return {
        "tracking-fo": tracking_plan(cfg, fo, 1.0, 1, 1),
        "tracking-hinf": tracking_plan(cfg, hinf, 1.1305, 2, 2**64 - 1),
        "disturbance-hinf": disturbance_plan(cfg, hinf, 1.0, 1, 3),
        "open-loop": open_loop_plan(cfg, np.linspace(3.0, 5.0, 2000), (0.001, 0.0, 0.001, 0.0), "identify-gain",
                                    info={"fit_start_s": 0.2}),
    }


def _digests(plan: ExperimentPlan, target_cfg) -> dict[str, str]:
    payload = load_message(plan).encode()
    return {
        "load": hashlib.sha256(payload).hexdigest(),
        "to_json": hashlib.sha256(plan.to_json()).hexdigest(),
        "describe": hashlib.sha256(json.dumps(plan.describe()).encode()).hexdigest(),
        "target": hashlib.sha256(plan_from_load(P.Load.decode(payload), target_cfg).to_json()).hexdigest(),
    }


@pytest.fixture(scope="module")
def golden_plans() -> dict[str, ExperimentPlan]:
    with lzma.open(GOLDEN_FILE, "rb") as fh:
        docs = dict(zip(GOLDEN, fh.read().splitlines(), strict=True))
    return {name: ExperimentPlan.from_json(doc) for name, doc in docs.items()}


@pytest.mark.parametrize("which", list(GOLDEN))
def test_real_plans_keep_their_bytes(golden_plans, which):
    got = _digests(golden_plans[which], load_config(overrides=GOLDEN_TARGET))
    assert got == GOLDEN[which]


def test_the_golden_plans_are_what_they_say(golden_plans):
    p = golden_plans
    assert [x.controller_name for x in p.values()] == ["fo", "hinf", "hinf", "none"]
    assert p["tracking-hinf"].delay_samples == 2173 and p["tracking-hinf"].tau_s / p["tracking-hinf"].Ts_s % 1 != 0
    assert p["tracking-hinf"].seed == 2**64 - 1 and p["open-loop"].controller is None
    assert all(x.loop and x.design_spec for x in list(p.values())[:3])


if __name__ == "__main__":  # rewrite GOLDEN_FILE and print the digests of this code
    built = _golden_plans()
    with lzma.open(GOLDEN_FILE, "wb", preset=9) as out:
        out.write(b"\n".join(plan.to_json() for plan in built.values()) + b"\n")
    stored = {name: ExperimentPlan.from_json(plan.to_json()) for name, plan in built.items()}
    print(json.dumps({name: _digests(plan, load_config(overrides=GOLDEN_TARGET)) for name, plan in stored.items()}, indent=4))
