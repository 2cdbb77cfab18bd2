"""Numbers and lists a user types are parsed strictly (:mod:`twomass.parse`), on every option of every command."""

from __future__ import annotations

import math

import pytest
import typer

from twomass.cli.main import build_app
from twomass.errors import InputError
from twomass.parse import parse_float, parse_int, split_items


@pytest.mark.parametrize("text, value", [("1", 1.0), ("-0.5", -0.5), ("+2.", 2.0), (".25", 0.25), ("1e-3", 1e-3),
                                         ("6.02E23", 6.02e23), (" 3 ", 3.0)])
def test_plain_decimal_numbers_parse_as_python_does(text, value):
    assert parse_float(text, "--x") == value == float(text)


@pytest.mark.parametrize("text", ["1_0", "0x10", "nan", "inf", "-infinity", "1e400", "", " ", "1,5", "1.2.3", "e3", "1e", "½"])
def test_anything_else_is_refused_naming_the_option(text):
    with pytest.raises(InputError, match=r"^--delay takes a (finite )?number") as exc:
        parse_float(text, "--delay")
    assert "\n" not in str(exc.value)
    if text == "1_0":
        assert float(text) == 10.0  # what Python would have done: the run at factor 10 of the issue


@pytest.mark.parametrize("text, ok", [("3", 3), ("-3", -3), ("+7", 7), ("3.0", None), ("1_0", None), ("0x3", None), ("", None)])
def test_whole_numbers(text, ok):
    if ok is None:
        with pytest.raises(InputError, match="takes a whole number"):
            parse_int(text, "--reps")
    else:
        assert parse_int(text, "--reps") == ok


def test_lists_keep_every_item_and_refuse_an_empty_one():
    assert split_items(["0.9,1.0", "1.1"], "--delay") == ["0.9", "1.0", "1.1"]
    assert split_items([" fo , hinf "], "--controller") == ["fo", "hinf"]
    assert split_items(None, "--delay") == []
    for bad in (["1,,2"], ["1,"], [","], [""], ["1", ""]):
        with pytest.raises(InputError, match="--delay has an empty item"):
            split_items(bad, "--delay")


def _params():
    def walk(cmd, path):
        for p in cmd.params:
            yield " ".join(path), p
        for name, sub in getattr(cmd, "commands", {}).items():
            yield from walk(sub, [*path, name])

    return list(walk(typer.main.get_command(build_app()), ["twomass"]))


def test_every_number_and_path_option_of_every_command_is_strict():
    """A new option cannot slip past: the command class makes every int, float and path parameter strict."""
    from typer._click.types import FloatParamType, IntParamType
    from typer.models import TyperPath

    params = _params()
    loose = [(cmd, p.opts) for cmd, p in params if type(p.type) in (IntParamType, FloatParamType) or isinstance(p.type, TyperPath)]
    assert loose == []
    strict = {type(p.type).__name__ for _cmd, p in params}
    assert {"_StrictNumber", "_NonEmptyPath"} <= strict
    assert sum(type(p.type).__name__ == "_StrictNumber" for _c, p in params) >= 15
    assert math.isfinite(parse_float("1e308", "--x"))


def test_an_option_with_an_optional_value_takes_its_default_when_bare():
    from twomass.cli.common import LIVE_WAIT_DEFAULT_S, optional_values

    d = f"{LIVE_WAIT_DEFAULT_S:g}"
    assert optional_values(["run", "tracking", "--live", "1", "--live-wait"]) == ["run", "tracking", "--live", "1", "--live-wait", d]
    assert optional_values(["run", "--live-wait", "--live", "1"]) == ["run", "--live-wait", d, "--live", "1"]
    assert optional_values(["run", "--live-wait", "5"]) == ["run", "--live-wait", "5"]
    assert optional_values(["run", "--live-wait", "-1"]) == ["run", "--live-wait", "-1"]  # a value (refused later), not bare
    assert optional_values(["run", "--", "--live-wait"]) == ["run", "--", "--live-wait"]
