"""Design for the user's rig: K_PIL's gain follows the plant, every design gets the paper's verdict,
no unstable loop reaches the rig, and a disturbance that would hit a limit is refused before any run.

References: the paper's Sec. 3 (PM >= 30 deg, a crossover similar to omega_c,inf = 1.49 rad/s, Table 1's
K = 213 giving 37.36 deg / GM 1.81), closed-loop eigenvalues with a high-order Pade approximation of the
delay, an analytic delay loop, and the nonlinear twin itself.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json

import control as ct
import numpy as np
import pytest

from twomass import model
from twomass.archive import open_archive
from twomass.cli.main import main
from twomass.config import load_config
from twomass.design import build_controller, design_stage, design_verdict, loop_stability
from twomass.design.stability import rhp_roots
from twomass.drivers import DriverSpec
from twomass.drivers.rig.emulator import serve_process
from twomass.errors import ConfigError, DesignWarning, InputError, LimitError
from twomass.experiments import campaign_plans, disturbance_plan, predict_disturbance_peaks, tracking_plan

from .conftest import SMALL_TOML, assert_one_line_error

RIG_A = {"plant": {"eta": 110.0}}              # test rig A, calibrated: the literal 213 leaves PM 0.6 deg
LITERAL_213 = {"design": {"fo": {"kpil_gain": 213.0}}}
RIG_190_90 = {"plant": {"k": 190.0, "eta": 90.0}}


def _cli(*args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in args])
    return code, out.getvalue(), err.getvalue()


def _merge(*tables):
    out: dict = {}
    for t in tables:
        for k, v in t.items():
            out[k] = {**out.get(k, {}), **v} if isinstance(v, dict) else v
    return out


def _toml(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- the gain rule

def test_the_rule_on_table_1_crosses_at_the_papers_frequency(ctrls):
    """K is solved for omega_c = 1.49 rad/s: 210.4 (paper's literal 213), PM 37.40 deg (paper 37.36), GM 1.87."""
    cfg = load_config()
    res = design_stage(cfg, ["fo"])["controllers"]["fo"]
    assert res["gain_rule"] == "crossover" and res["target_crossover_rad_s"] == 1.49
    assert res["crossover_rad_s"] == pytest.approx(1.49, abs=1e-6)
    assert res["kpil_gain"] == pytest.approx(210.4, rel=0.005)
    assert res["phase_margin_deg"] == pytest.approx(37.36, abs=0.1)   # paper, as printed
    assert res["gain_margin"] == pytest.approx(1.87, abs=0.01)        # the printed controller evaluated here
    # independently of the rule's code: the loop's magnitude at 1.49 rad/s, from the polynomials
    C, G = ctrls["fo"].C_r, model.g_yu(cfg.plant)
    s = 1j * 1.49
    mag = abs(np.polyval(C.num[0][0], s) / np.polyval(C.den[0][0], s) * np.polyval(G.num[0][0], s) / np.polyval(G.den[0][0], s))
    assert mag == pytest.approx(1.0, abs=1e-9)


def test_the_rule_follows_a_less_damped_rig():
    """Rig A (eta = 110): the rule's gain halves and the paper's 30 deg hold; the literal 213 keeps 0.6 deg."""
    rule = design_stage(load_config(overrides=RIG_A), ["fo"])["controllers"]["fo"]
    assert rule["crossover_rad_s"] == pytest.approx(1.49, abs=1e-6)
    assert rule["phase_margin_deg"] >= 30.0 and rule["spec"]["ok"]
    assert rule["kpil_gain"] == pytest.approx(114.9, rel=0.005)  # roughly 210.4 * 110 / 200: the loop gain scales with 1/eta
    with pytest.warns(DesignWarning, match="C_FO violates the specification: phase margin 0.6"):
        lit = design_stage(load_config(overrides=_merge(RIG_A, LITERAL_213)), ["fo"])["controllers"]["fo"]
    assert lit["gain_rule"] == "literal" and lit["kpil_gain"] == 213.0 and lit["target_crossover_rad_s"] is None
    assert lit["crossover_rad_s"] == pytest.approx(3.173, abs=2e-3)
    assert lit["phase_margin_deg"] == pytest.approx(0.6, abs=0.1)


def test_the_hinf_rule_matches_the_resynthesised_crossover():
    cfg = load_config(overrides={"design": {"fo": {"crossover_rad_s": "hinf"}}})
    res = design_stage(cfg)["controllers"]
    assert res["fo"]["gain_rule"] == "hinf_crossover"
    assert res["fo"]["crossover_rad_s"] == pytest.approx(res["hinf"]["crossover_rad_s"], abs=1e-6)
    assert res["fo"]["target_crossover_rad_s"] == pytest.approx(res["hinf"]["crossover_rad_s"], rel=1e-12)


@pytest.mark.parametrize("over, match", [
    ({"design": {"fo": {"kpil_gain": 213.0, "crossover_rad_s": 1.5}}}, "both set"),
    ({"design": {"fo": {"crossover_rad_s": "fast"}}}, "crossover frequency > 0"),
    ({"design": {"fo": {"crossover_rad_s": -1.0}}}, "crossover frequency > 0"),
    ({"design": {"fo": {"kpil_gain": 0.0}}}, "kpil_gain' must be > 0"),
    ({"design": {"min_phase_margin_deg": 95.0}}, "must lie in 0..90"),
    ({"design": {"min_gain_margin": 0.5}}, "must be >= 1"),
])
def test_gain_rule_and_specification_config_errors(over, match):
    with pytest.raises(ConfigError, match=match):
        load_config(overrides=over)


def test_both_gain_and_crossover_in_files_is_one_line_exit_2(tmp_path):
    a = _toml(tmp_path, "a.toml", "[design.fo]\ncrossover_rad_s = 1.6\n")
    b = _toml(tmp_path, "b.toml", "[design.fo]\nkpil_gain = 200.0\n")
    code, _, err = _cli("--config", a, "--config", b, "design", "--out", tmp_path / "d")
    assert code == 2
    assert_one_line_error(err)
    assert "'design.fo.kpil_gain' and 'design.fo.crossover_rad_s' are both set" in err
    assert not (tmp_path / "d").exists()


def test_a_literal_gain_round_trips_through_the_full_toml(tmp_path):
    """The full configuration a run archives holds the gain or the rule, never both, and loads back equal."""
    for over in (LITERAL_213, {}):
        cfg = load_config(overrides=over)
        p = _toml(tmp_path, "full.toml", cfg.to_toml())
        again = load_config([p])
        assert again == cfg and again.digest() == cfg.digest()


# --------------------------------------------------------------------------- the verdict

def test_the_verdict_reports_a_violation_and_design_still_exits_0(tmp_path):
    f = _toml(tmp_path, "a.toml", "[plant]\neta = 110.0\n[design.fo]\nkpil_gain = 213.0\n")
    code, out, err = _cli("--config", f, "design", "--controller", "fo", "--out", tmp_path / "d", "--json")
    assert code == 0
    spec = json.loads(out)["controllers"]["fo"]["spec"]
    assert spec["ok"] is False
    assert any("phase margin 0.6° at 3.173 rad/s is below the specified 30°" in v for v in spec["violations"])
    assert any("at 1.1 tau_n unstable (2 closed-loop roots in the right half plane)" in v for v in spec["violations"])
    # at tau_n the design model keeps its 0.6 deg, but the actuator's slope at the stroke's end tips it over
    assert spec["stability"]["1"]["unstable_on"] == "the actuator linearised at x1 = 0 mm"
    assert spec["stability"]["0.9"]["stable"] and not spec["stability"]["1.1"]["stable"]
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and "C_FO violates the specification" in warnings[0]
    code, out, err = _cli("--config", f, "design", "--controller", "fo", "--out", tmp_path / "d")
    assert code == 0 and "VIOLATED: phase margin 0.6°" in out and "K_PIL gain 213 V/m, as given" in out


def test_defaults_meet_the_specification_and_rig_b_is_a_narrow_violation():
    """Table 1: both designs meet PM >= 30 deg; rig B's re-synthesised C_inf lands at 29.9 deg, and says so."""
    for name in ("fo", "hinf"):
        assert design_verdict(load_config(), build_controller(load_config(), name)).ok
    cfg = load_config(overrides={"plant": {"k": 170.0, "eta": 140.0}})
    v = design_verdict(cfg, build_controller(cfg, "hinf"))
    assert not v.ok and len(v.violations) == 1 and "phase margin 29.9" in v.violations[0]
    assert all(s.stable for s in v.stability.values())
    # a gain margin, when asked for, is checked too
    cfg = load_config(overrides={"design": {"min_gain_margin": 2.0}})
    v = design_verdict(cfg, build_controller(cfg, "fo"))
    assert not v.ok and v.violations == ("gain margin 1.87 is below the specified 2",)


# --------------------------------------------------------------------------- the stability test itself

@pytest.mark.parametrize("k, tau_s", [(1.0, 1.5), (1.0, 1.6), (1.0, 0.0), (2.0, 5.0), (3.0, 9.0)])
def test_rhp_roots_of_an_integrator_with_delay_are_analytic(k, tau_s):
    """``s + k e^{-tau s}``: a root pair crosses ``s = +-j k`` into the right half plane at each
    ``k tau = pi / 2 + 2 pi n``, so ``k tau < pi / 2`` is stable and ``k tau = 10`` has 4 roots there."""
    crossings = sum(1 for n in range(100) if np.pi / 2 + 2 * np.pi * n < k * tau_s)
    assert rhp_roots([k], [1.0, 0.0], tau_s) == (2 * crossings, False)
    assert crossings == {0.0: 0, 1.5: 0, 1.6: 1, 10.0: 2, 27.0: 5}[k * tau_s]


@pytest.mark.parametrize("over", [{}, RIG_A, _merge(RIG_A, LITERAL_213), _merge(RIG_190_90, LITERAL_213)])
@pytest.mark.parametrize("factor", [0.0, 0.9, 1.1, 2.5])
def test_loop_stability_agrees_with_pade_eigenvalues(over, factor):
    """The argument principle on the exact delay against the closed-loop poles with a Pade(12) delay."""
    cfg = load_config(overrides=over)
    G, tau = model.g_yu(cfg.plant), factor * model.nominal_delay(cfg.plant)
    for name in ("fo", "hinf"):
        L0 = build_controller(cfg, name).C_fb * G
        pade = ct.tf(*ct.pade(tau, 12)) if tau > 0 else ct.tf([1.0], [1.0])
        A = ct.feedback(ct.ss(L0.to_tf()) * ct.ss(pade)).A
        assert loop_stability(L0, tau).rhp_roots == int(np.sum(np.linalg.eigvals(A).real > 0)), (name, over, factor)


# --------------------------------------------------------------------------- nothing unstable reaches the rig

@pytest.fixture(scope="module")
def emulator():
    with serve_process() as target:
        yield target


@pytest.mark.slow  # an emulator process and a diverging rig run: about 5 s on 2 cores; CI runs it
def test_an_unstable_plan_is_refused_before_any_upload(tmp_path, emulator):
    # a disturbance small enough for the limit check: the loop check is what refuses
    f = _toml(tmp_path, "a.toml", SMALL_TOML + "amplitude_V = 0.05\n[plant]\neta = 110.0\n[design.fo]\nkpil_gain = 213.0\n")
    arch = tmp_path / "arch"
    for cmd, first, margin in ((["run", "tracking", "--controller", "fo", "--delay", "1.1"], "1.1", "phase margin -6.4° at 3.173 rad/s"),
                               (["campaign"], "1", "phase margin 0.6° at 3.173 rad/s")):
        code, _, err = _cli("--config", f, *cmd, "--driver", "rig", "--target", emulator, "--archive", arch)
        assert code == 2, err
        errors = [line for line in err.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and "Traceback" not in err
        assert f"refusing to run on the rig: C_FO at {first} tau_n: unstable (2 closed-loop roots" in errors[0]
        assert margin in errors[0] and "--allow-unstable" in errors[0]
        assert not arch.exists()  # nothing archived, not even an empty archive
    # with --allow-unstable the plan reaches the target, and the twin behind it oscillates as predicted
    code, _, err = _cli("--config", f, "run", "tracking", "--controller", "fo", "--delay", "1.1", "--driver", "rig",
                        "--target", emulator, "--archive", arch, "--allow-unstable", "--json")
    runs = open_archive(arch).runs()
    assert len(runs) == 1 and code in (0, 1), err
    row = runs.iloc[0]
    spec = open_archive(arch).metadata(row["run_id"])["design_spec"]  # the run records the verdict
    assert spec["ok"] is False and "phase margin 0.6°" in spec["violations"][0]
    s = open_archive(arch).samples(row["run_id"])
    e = (s["r_m"] - s["y_m"]).to_numpy()
    assert np.max(np.abs(e[-5000:])) > 1e-3  # the last second: > 1 mm of oscillation (the rule's stable loop: < 0.3 mm)


def test_the_twin_runs_an_unstable_plan_with_a_warning(tmp_path):
    f = _toml(tmp_path, "a.toml", SMALL_TOML + "[plant]\neta = 110.0\n[design.fo]\nkpil_gain = 213.0\n")
    _, _, err = _cli("--config", f, "run", "tracking", "--controller", "fo", "--delay", "1.1", "--archive", tmp_path / "arch")
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert any("C_FO at 1.1 tau_n: unstable (2 closed-loop roots" in w and "the run may diverge" in w for w in warnings)
    assert sum("the run may diverge" in w for w in warnings) == 1  # once, however often the plans are checked
    assert len(open_archive(tmp_path / "arch").runs()) == 1


def test_plans_record_the_loop_and_the_verdict(cfg, ctrls):
    plan = tracking_plan(cfg, ctrls["fo"], 1.0, 1, 1)
    assert plan.loop["stable"] and plan.loop["rhp_roots"] == 0
    assert plan.loop["phase_margin_deg"] == pytest.approx(37.40, abs=0.05)
    assert plan.design_spec == {"ok": True, "violations": []}
    assert plan.describe()["loop"] == plan.loop and plan.describe()["design_spec"] == plan.design_spec


# --------------------------------------------------------------------------- a disturbance that would hit a limit

def test_the_disturbance_prediction_matches_the_nonlinear_twin():
    """On the rig with k 190, eta 90 at 0.3 V (no limit reached): the predicted extremes of y, x1 and u
    against the twin's record (sensor noise off), within 0.2 mm and 0.03 V."""
    cfg = load_config(overrides={**RIG_190_90, "sim": {"sensor_noise_std_m": 0.0}})
    k0 = int(round(cfg.protocol.disturbance.start_s / cfg.rig.Ts_s))
    for name, factor in (("hinf", 1.1), ("fo", 1.0)):
        ctrl = build_controller(cfg, name)
        plan = disturbance_plan(cfg, ctrl, factor, 2, 2, amplitude_V=0.3)
        drv = DriverSpec().make(cfg)
        drv.load(plan)
        batches = list(drv.run())
        y, x1, u = (np.concatenate([getattr(b, a) for b in batches]) for a in ("y_m", "x1_m", "u_V"))
        pk = predict_disturbance_peaks(cfg, ctrl, plan.d_V[k0:], plan.tau_s)
        jit = cfg.rig.jitter_amplitude_V
        assert pk["y_min_m"] == pytest.approx(y.min(), abs=2e-4) and pk["y_max_m"] == pytest.approx(y.max(), abs=2e-4)
        assert pk["x1_min_m"] == pytest.approx(x1.min(), abs=2e-4) and pk["x1_max_m"] == pytest.approx(x1.max(), abs=2e-4)
        assert pk["u_min_V"] == pytest.approx(u.min(), abs=0.03) and pk["u_max_V"] == pytest.approx(u.max(), abs=0.03)
        assert pk["u_max_V"] - pk["u_min_V"] > 2 * jit


@pytest.mark.slow  # 36 plans' limit checks twice and a refused campaign: about 5 s on 2 cores; CI runs it
def test_a_disturbance_that_would_hit_a_limit_is_refused_before_any_run(tmp_path):
    """k 190, eta 90: at 0.45 V three disturbance runs hit the stroke watchdog on the twin; the campaign says so first."""
    cfg = load_config(overrides=RIG_190_90)
    ctrls = {n: build_controller(cfg, n) for n in ("fo", "hinf")}
    with pytest.raises(LimitError) as exc:
        campaign_plans(cfg, ctrls, ["disturbance"])
    assert "3 of 18 disturbance plans are refused" in str(exc.value)
    assert 0.35 < exc.value.admissible_V < 0.43
    plans = campaign_plans(cfg, ctrls, ["disturbance"], amplitude_V=exc.value.admissible_V)  # the amplitude it names is admitted
    assert len(plans) == 18
    f = _toml(tmp_path, "m.toml", "[plant]\nk = 190.0\neta = 90.0\n")
    code, _, err = _cli("--config", f, "campaign", "--archive", tmp_path / "arch")
    assert code == 2
    assert_one_line_error(err)
    assert "would reach" in err and f"largest admissible over all of them: {exc.value.admissible_V:.3f} V" in err
    assert not (tmp_path / "arch").exists()
    with pytest.raises(InputError, match=r"the stroke watchdog on y|the active mass' end stops"):
        disturbance_plan(cfg, ctrls["hinf"], 1.1, 2, 2)


# --------------------------------------------------------------------------- after review: the edges

def test_a_steep_u_ss_is_an_unstable_loop_on_the_model_and_on_the_twin():
    """u_ss falling 60 V/m across the stroke acts as a negative spring on the active mass: the design model
    (the paper's G_yu) still calls the loop stable, the actuator linearised at the stroke's end does not --
    and the nonlinear twin agrees (the run swings from end stop to end stop)."""
    cfg = load_config(overrides={"actuator": {"u_ss_coeffs": [4.3, -60.0, 100.0]}, "sim": {"sensor_noise_std_m": 0.0}})
    for name in ("fo", "hinf"):
        ctrl = build_controller(cfg, name)
        plan = tracking_plan(cfg, ctrl, 1.0, 1, 1)
        assert plan.loop["stable"] is False and plan.loop["unstable_on"] == "the actuator linearised at x1 = 0 mm"
        drv = DriverSpec().make(cfg)
        drv.load(plan)
        x1 = np.concatenate([b.x1_m for b in drv.run()])
        assert x1.min() <= cfg.rig.x1_min_m + 1e-6 and x1.max() >= cfg.rig.x1_max_m - 1e-6


def test_the_guard_fails_closed_on_a_plan_without_a_prediction_for_its_delay(cfg, ctrls):
    from twomass.engine import check_loops
    from twomass.experiments.protocols import at_delay

    rig = DriverSpec("rig", "127.0.0.1:1")
    plan = tracking_plan(cfg, ctrls["hinf"], 1.0, 1, 1)
    check_loops([plan], rig)  # predicted, stable: fine
    for stale in (at_delay(cfg, plan, 2.0), dataclasses.replace(plan, tau_s=2 * plan.tau_s), dataclasses.replace(plan, loop={})):
        with pytest.raises(InputError, match="carries no prediction of its loop at its delay"):
            check_loops([stale], rig)
    check_loops([at_delay(cfg, plan, 2.0)], DriverSpec())  # the twin runs it (sweeps build such plans)


def test_high_order_loops_and_roots_on_the_axis_are_counted():
    """Oustaloup N = 20 gave polynomials that overflow at the contour's far end ("marginal" everywhere before);
    ``k e^{-tau s}/s`` at ``k tau = 5 pi / 2`` has a pair on the axis and a pair right of it."""
    cfg = load_config(overrides={"design": {"fo": {"oustaloup_N": 20}}})
    v = design_verdict(cfg, build_controller(cfg, "fo"))
    assert v.ok, v.violations
    assert rhp_roots([1.0], [1.0, 0.0], 5 * np.pi / 2) == (2, True)


def test_a_constant_disturbance_and_the_resting_command_are_predicted(cfg, ctrls):
    """The DC bin (0/0 at an integrator) is taken as its limit: a constant d is predicted finitely, and the
    command rests at u_ss(x1_0) as the plan holds it, so the twin's extremes of u match to 1 mV."""
    pk = predict_disturbance_peaks(cfg, ctrls["fo"], np.full(50000, 0.1), model.nominal_delay(cfg.plant))
    assert all(np.isfinite(list(pk.values())))
    twin = load_config(overrides={"sim": {"sensor_noise_std_m": 0.0}})
    k0 = int(round(twin.protocol.disturbance.start_s / twin.rig.Ts_s))
    for name in ("fo", "hinf"):
        ctrl = build_controller(twin, name)
        plan = disturbance_plan(twin, ctrl, 1.0, 1, 1)
        drv = DriverSpec().make(twin)
        drv.load(plan)
        u = np.concatenate([b.u_V for b in drv.run()])
        pk = predict_disturbance_peaks(twin, ctrl, plan.d_V[k0:], plan.tau_s)
        assert abs(u.min() - pk["u_min_V"]) < 1e-3 and abs(u.max() - pk["u_max_V"]) < 1e-3


def test_the_specification_judges_without_changing_the_runs():
    """min_phase_margin_deg and min_gain_margin are not in the digest (a campaign resumes after a change), and the
    crossover the rule solves for must lie in the band the margins are searched in."""
    assert load_config(overrides={"design": {"min_phase_margin_deg": 45.0, "min_gain_margin": 1.5}}).digest() == load_config().digest()
    with pytest.raises(ConfigError, match=r"crossover_rad_s' must lie in 0\.001\.\.1000"):
        load_config(overrides={"design": {"fo": {"crossover_rad_s": 1e-5}}})
