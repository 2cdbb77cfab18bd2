"""Parameters: defaults from Table 1, TOML overrides, validation with one-line errors."""

from __future__ import annotations

import math
import re

import pytest

from twomass.config import load_config
from twomass.errors import ConfigError

from .conftest import assert_one_line_error, run_twomass


def test_defaults_are_table_1(cfg):
    p = cfg.plant
    assert (p.k, p.m, p.M, p.eta, p.zeta, p.Psi, p.R, p.g) == (200.0, 0.6, 0.75, 200.0, 0.02, 17.16, 5.23, 9.81)
    assert cfg.rig.Ts_s == 2e-4
    assert cfg.design.fo.kpil_gain is None and cfg.design.fo.crossover_rad_s == 1.49  # the gain rule, at the paper's crossover
    assert cfg.design.hinf.w2_pole_rad_s == 2850.0
    assert cfg.protocol.delay_factors == (0.9, 1.0, 1.1)


def test_toml_override_and_later_file_wins(tmp_path):
    a = tmp_path / "a.toml"
    b = tmp_path / "b.toml"
    a.write_text("[plant]\nk = 250\nm = 0.5\n[sim.plant]\nzeta = 0.01\n")
    b.write_text("[plant]\nk = 260.0\n")
    cfg = load_config([a, b])
    assert cfg.plant.k == 260.0 and cfg.plant.m == 0.5
    assert cfg.sim_plant.zeta == 0.01 and cfg.plant.zeta == 0.02
    assert cfg.sources == (str(a), str(b))


def test_digest_changes_with_a_parameter_that_shapes_runs(cfg):
    assert load_config(overrides={"plant": {"k": 201.0}}).digest() != cfg.digest()
    assert load_config(overrides={"sim": {"plant": {"k": 201.0}}}).digest() != cfg.digest()
    assert load_config(overrides={"protocol": {"tracking": {"r1_m": 0.012}}}).digest() != cfg.digest()
    assert load_config().digest() == cfg.digest()
    # what only selects runs or configures other stages does not invalidate archived runs
    assert load_config(overrides={"protocol": {"repetitions": 5, "delay_factors": [1.0]}}).digest() == cfg.digest()
    assert load_config(overrides={"link": {"heartbeat_s": 0.5}}).digest() == cfg.digest()


def test_config_round_trips_through_toml(tmp_path, cfg):
    f = tmp_path / "full.toml"
    f.write_text(load_config(overrides={"sim": {"plant": {"k": 230.0}}}).to_toml())
    again = load_config([f])
    assert again.digest() == load_config(overrides={"sim": {"plant": {"k": 230.0}}}).digest()


@pytest.mark.parametrize(
    "text, key",
    [
        ("[plant]\nm = -0.6\n", "plant.m"),
        ("[plant]\nM = 0\n", "plant.M"),
        ("[plant]\nk = nan\n", "plant.k"),
        ("[plant]\nkk = 1.0\n", "plant.kk"),
        ("[design.fo]\nnu = inf\n", "design.fo.nu"),
        ("[sim.plant]\nmass = 1.0\n", "sim.plant.mass"),
        ("[protocol]\nrepetitions = 0\n", "protocol.repetitions"),
        ("[plant]\nk = \"stiff\"\n", "plant.k"),
        ("[rig]\nu_min_V = 12.0\n", "rig.u_min_V"),
        ("[nonsense]\nx = 1\n", "nonsense"),
    ],
)
def test_bad_values_name_the_key(tmp_path, text, key):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_config([f])
    assert key in str(exc.value)
    assert "\n" not in str(exc.value)


def test_malformed_and_missing_files(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("[plant\nk = 1\n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_config([f])
    with pytest.raises(ConfigError, match="file not found"):
        load_config([tmp_path / "absent.toml"])


@pytest.mark.parametrize(
    "text",
    ["[plant]\nm = -1\n", "[plant]\nk = nan\n", "[plant]\nbogus = 3\n", "[plant\n"],
)
def test_cli_bad_config_one_line_exit_2(tmp_path, text):
    f = tmp_path / "c.toml"
    f.write_text(text)
    res = run_twomass("--config", f, "design", "--out", tmp_path / "d")
    assert res.returncode == 2
    assert_one_line_error(res.stderr)


def test_cli_missing_config_exit_2(tmp_path):
    res = run_twomass("--config", tmp_path / "nope.toml", "design")
    assert res.returncode == 2
    assert_one_line_error(res.stderr)
    assert "nope.toml" in res.stderr


def _float_fields(cls, prefix=""):
    """Every float (and tuple-of-float) key of the schema, as dotted paths."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if f.name == "sources":  # where the config came from, not a parameter
            continue
        if dataclasses.is_dataclass(hint):
            yield from _float_fields(hint, f"{prefix}{f.name}.")
        elif hint is float or typing.get_origin(hint) is tuple:
            yield f"{prefix}{f.name}", hint is float


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_float_key_refuses_non_finite_values(bad):
    """TOML's nan/inf parse to floats the loader must refuse: they would poison every derived number."""
    from twomass.config import Config

    default = load_config().to_dict()
    keys = list(_float_fields(Config))
    assert len(keys) > 60  # the whole schema, not a sample of it
    for key, scalar in keys:
        *tables, name = key.split(".")
        over: dict = {}
        node = over
        for t in tables:
            node = node.setdefault(t, {})
        value = default
        for part in key.split("."):
            value = value[part]
        node[name] = bad if scalar else [bad, *list(value)[1:]]
        with pytest.raises(ConfigError, match=rf"'{re.escape(key)}(\[0\])?' must be finite"):
            load_config(overrides=over)
