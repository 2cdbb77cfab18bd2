"""Configuration values that pass field checks one by one but crash, hang or exhaust memory later.

Each must be refused by ``load_config`` with a one-line ConfigError naming the key.
"""

from __future__ import annotations

import pytest

from twomass.config import MAX_REPETITIONS, MAX_RUN_SAMPLES, MAX_SEED, load_config
from twomass.errors import ConfigError

from .conftest import assert_one_line_error, run_twomass


@pytest.mark.parametrize(
    "text, key",
    [
        ("[design.fo]\noustaloup_N = 10000\n", "design.fo.oustaloup_N"),
        ("[design.fo]\noustaloup_N = 0\n", "design.fo.oustaloup_N"),
        ("[design.fo]\npade_order = 11\n", "design.fo.pade_order"),
        ("[design.hinf]\npade_order = 50\n", "design.hinf.pade_order"),
        ("[design.hinf]\nreduced_order = 9\n", "design.hinf.reduced_order"),  # full order is pade_order 2 + 6 = 8
        ("[design.hinf]\nreduced_order = 0\n", "design.hinf.reduced_order"),
        ("[design.fo]\nkpil_zeros_rad_s = [2.0]\n", "design.fo.kpil_zeros_rad_s"),
        ("[design.fo]\nkpil_zeros_rad_s = [2.0, 1.0, 0.5]\n", "design.fo.kpil_zeros_rad_s"),
        ("[rig]\nTs_s = 1e9\n", "rig.Ts_s"),
        ("[rig]\nTs_s = 1e-12\n", "rig.Ts_s"),
        ("[rig]\nTs_s = 0.01\njitter_freq_rad_s = 400.0\n", "rig.jitter_freq_rad_s"),  # above pi/Ts = 314 rad/s
        ("[protocol.tracking]\nhorizon_s = 1e12\n", "protocol.tracking.horizon_s"),
        ("[protocol.disturbance]\nhorizon_s = 1e12\n", "protocol.disturbance.horizon_s"),
        ("[protocol]\ndelay_factors = []\n", "protocol.delay_factors"),
        ("[protocol]\ndelay_factors = [0.0]\n", "protocol.delay_factors"),
        ("[protocol]\nseed = 9223372036854775807\n", "protocol.seed"),
        ("[protocol]\nseed = -1\n", "protocol.seed"),
        ("[protocol]\nseed = 1.0\n", "protocol.seed"),
        ("[protocol]\nseed = true\n", "protocol.seed"),
        ("[protocol]\nrepetitions = 100000\n", "protocol.repetitions"),
        ("[protocol]\nrepetitions = 2.0\n", "protocol.repetitions"),
        ("[design.fo]\noustaloup_N = 1.0\n", "design.fo.oustaloup_N"),
        ("[protocol.tracking]\nr1_m = 0.5\n", "protocol.tracking.r1_m"),
        ("[protocol.tracking]\nr0_m = -0.01\n", "protocol.tracking.r0_m"),
        ("[protocol.disturbance]\nx0 = [0.01, 0.0, 0.03, 0.0]\n", "protocol.disturbance.x0[2]"),
    ],
)
def test_values_that_would_crash_later_are_refused(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config([f])
    msg = str(exc.value)
    assert key in msg and "\n" not in msg


@pytest.mark.parametrize("text, key", [
    ("[protocol]\ndelay_factors = [1e9]\n", "protocol.delay_factors[0]"),
    ("[protocol]\ndelay_factors = [1.0, 60.0]\n", "protocol.delay_factors[1]"),  # 60 tau_n = 23 s > the 21 s run
])
def test_a_delay_longer_than_the_run_is_refused_by_the_model_check(tmp_path, text, key):
    """The delays against the runs need the model (tau_n): :func:`twomass.model.check_delays`, which every
    command applies to its configuration (the schema alone cannot, as the model depends on it)."""
    from twomass.cli.main import main
    from twomass.model import check_delays

    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        check_delays(load_config([f]))
    assert key in str(exc.value) and "not shorter than the 21 s" in str(exc.value)
    assert main(["--config", str(f), "design", "--out", str(tmp_path / "d")]) == 2
    assert not (tmp_path / "d").exists()


def test_limits_are_inclusive_where_they_should_be():
    ok = load_config(overrides={
        "design": {"fo": {"oustaloup_N": 20, "pade_order": 10}, "hinf": {"pade_order": 10, "reduced_order": 16}},
        "protocol": {"repetitions": MAX_REPETITIONS, "seed": MAX_SEED - MAX_REPETITIONS, "delay_factors": [50.0]},
        "rig": {"Ts_s": 0.01, "jitter_freq_rad_s": 300.0},
    })
    assert ok.protocol.seed + ok.protocol.repetitions == MAX_SEED
    assert ok.design.fo.oustaloup_N == 20 and ok.rig.Ts_s == 0.01
    with pytest.raises(ConfigError, match=r"protocol\.seed"):
        load_config(overrides={"protocol": {"repetitions": 2, "seed": MAX_SEED - 1}})


def test_run_length_is_bounded_by_max_run_samples():
    Ts = 2e-4
    longest = MAX_RUN_SAMPLES * Ts - 1.0  # start_s is 1 s
    assert load_config(overrides={"protocol": {"tracking": {"horizon_s": longest}}}).protocol.tracking.horizon_s == longest
    with pytest.raises(ConfigError, match=r"protocol\.tracking\.start_s \+ protocol\.tracking\.horizon_s\) / rig\.Ts_s"):
        load_config(overrides={"protocol": {"tracking": {"horizon_s": longest + 1.0}}})


def test_integers_still_accept_integers():
    cfg = load_config(overrides={"protocol": {"seed": 7, "repetitions": 2}})
    assert (cfg.protocol.seed, cfg.protocol.repetitions) == (7, 2)
    assert isinstance(cfg.protocol.seed, int)


@pytest.mark.parametrize(
    "text",
    ["[protocol]\nrepetitions = 100000\n", "[rig]\nTs_s = 1e-12\n", "[protocol]\nseed = 1.0\n", "[protocol.tracking]\nr1_m = 0.5\n"],
)
def test_cli_refuses_them_before_running(tmp_path, text):
    f = tmp_path / "c.toml"
    f.write_text(text)
    res = run_twomass("--config", f, "run", "tracking", "--controller", "fo", "--delay", "1.0", "--reps", "1",
                      "--archive", tmp_path / "a", timeout=120)
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    assert "config:" in res.stderr
    assert not (tmp_path / "a").exists()  # refused before the archive is opened
