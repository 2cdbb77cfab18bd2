"""Plans built as they are consumed (:class:`twomass.experiments.PlanSet`): equal to those built at once, named
without being built, and light however many there are (issue 22)."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

from twomass.design import build_controller
from twomass.errors import LimitError
from twomass.experiments import PlanSet, campaign_plans, disturbance_plan, tracking_plan

from .conftest import make_cfg, short_protocol


@pytest.fixture(scope="module")
def cfg():
    return make_cfg(short_protocol(2.0, disturbance_horizon_s=1.5))


@pytest.fixture(scope="module")
def ctrls(cfg):
    return {n: build_controller(cfg, n) for n in ("fo", "hinf")}


def test_each_plan_equals_the_one_built_at_once(cfg, ctrls):
    plans = campaign_plans(cfg, ctrls, delay_factors=[0.9, 1.1], repetitions=2, seed=7)
    assert isinstance(plans, PlanSet) and len(plans) == 2 * 2 * 2 * 2
    i = 0
    for protocol in ("tracking", "disturbance"):
        for name, ctrl in ctrls.items():
            for f in (0.9, 1.1):
                for rep in (1, 2):
                    eager = (tracking_plan(cfg, ctrl, f, rep, 7 + rep) if protocol == "tracking"
                             else disturbance_plan(cfg, ctrl, f, rep, 7 + rep))
                    lazy = plans[i]
                    assert plans.key(i) == lazy.key == eager.key == f"{protocol}/{name}/{f:g}/{rep}/{7 + rep}"
                    assert lazy.to_json() == eager.to_json(), lazy.key  # every field, every sample, to the bit
                    assert plans[i].to_json() == lazy.to_json()  # built again: the same
                    i += 1
    assert plans.keys() == [p.key for p in plans]
    assert len(plans.headers()) == 2 * 2 * 2  # one per protocol, controller and delay


def test_repetitions_share_their_signals_read_only(cfg, ctrls):
    plans = campaign_plans(cfg, ctrls, ["tracking"], delay_factors=[1.0], repetitions=3)
    a, b = plans[0], plans[2]
    assert a.r_m is b.r_m and a.u_ff_V is b.u_ff_V and a.d_V is b.d_V  # computed once for every repetition
    with pytest.raises(ValueError, match="read-only"):
        a.r_m[0] = 1.0
    dist = campaign_plans(cfg, ctrls, ["disturbance"], delay_factors=[1.0], repetitions=2)
    assert dist[0].u_ff_V is dist[1].u_ff_V and not np.array_equal(dist[0].d_V, dist[1].d_V)  # each seed its own noise


@pytest.mark.slow  # 1.1 s on 2 cores: CI runs it
def test_many_plans_cost_no_memory_until_taken(cfg, ctrls):
    """900 disturbance plans held 760 MB of arrays when built at once; described, they hold none (the limit check
    draws each seed's noise once, and lets it go)."""
    one = ctrls["fo"]
    tracemalloc.start()
    try:
        plans = campaign_plans(cfg, {"fo": one}, ["disturbance"], delay_factors=[0.9, 1.0, 1.1], repetitions=300)
        _, peak = tracemalloc.get_traced_memory()
        held, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    n_bytes = plans[0].d_V.nbytes  # one plan's disturbance
    assert len(plans) == 900
    assert held < 20 * n_bytes and peak < 40 * n_bytes, (held / n_bytes, peak / n_bytes)  # not 900 x 3 arrays


def test_a_disturbance_refused_for_one_plan_is_refused_before_any_is_built(cfg, ctrls):
    """The limits are checked for every plan when the set is made (not when a plan is taken), and the message
    names the first plan refused in the plans' order, as before."""
    with pytest.raises(LimitError) as exc:
        campaign_plans(cfg, ctrls, ["disturbance"], amplitude_V=5.0, repetitions=2)
    msg = str(exc.value)
    assert "with C_FO at 0.9 tau_n, seed 1" in msg and "of 12 disturbance plans are refused" in msg
    ok = campaign_plans(cfg, ctrls, ["disturbance"], amplitude_V=exc.value.admissible_V, repetitions=2)
    assert len(ok) == 12


def test_a_list_of_plans_is_a_set_as_it_is(cfg, ctrls):
    built = [tracking_plan(cfg, ctrls["fo"], 1.0, r, r) for r in (1, 2)]
    s = PlanSet.of(built)
    assert s[0] is built[0] and s[-1] is built[1] and s.keys() == [p.key for p in built] and PlanSet.of(s) is s
    with pytest.raises(IndexError):
        s[2]


def test_results_are_handed_on_in_the_plans_order_whatever_order_they_end_in():
    """``PlanOrder``: what ``run`` prints one line per run with, in parallel as one at a time."""
    from twomass.engine import PlanOrder, RunFailure
    from twomass.status import RunStatus

    got: list[str] = []
    order = PlanOrder(["a", "b", "c", "d"], lambda r: got.append(r.plan_key))

    def end(key: str) -> None:
        order.add(RunFailure(key, RunStatus.FAILED, "x"))

    end("c")
    assert got == []  # held until a and b have ended
    end("a")
    assert got == ["a"]
    end("x")  # not one of the plans: after them all
    end("b")
    assert got == ["a", "b", "c"]
    order.flush()  # d never ended: what waited behind it comes out in order
    assert got == ["a", "b", "c", "x"]
