"""The test suite's own conventions: what conftest marks slow by fixture name names real fixtures."""

from __future__ import annotations

import ast
from pathlib import Path

from .conftest import SLOW_FIXTURES, make_cfg, merge, short_protocol


def _fixture_names() -> set[str]:
    names = set()
    for path in Path(__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef) and any("fixture" in ast.unparse(d) for d in node.decorator_list):
                names.add(node.name)
    return names


def test_every_slow_fixture_name_is_a_fixture():
    assert _fixture_names() >= SLOW_FIXTURES, SLOW_FIXTURES - _fixture_names()


def test_the_config_factories_merge_key_by_key():
    assert merge({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}}) == {"a": {"b": 1, "c": 3}}
    cfg = make_cfg(short_protocol(2.0, repetitions=1), {"protocol": {"tracking": {"start_s": 0.5}}})
    assert cfg.protocol.tracking.horizon_s == 2.0 and cfg.protocol.tracking.start_s == 0.5
    assert cfg.protocol.disturbance.horizon_s == 2.0 and cfg.protocol.repetitions == 1
