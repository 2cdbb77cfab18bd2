"""Shell completion offers values (issue 23): protocols, controllers and the archive's run ids, in a real process."""

from __future__ import annotations

import numpy as np
import pytest

from twomass.archive import open_archive

from .conftest import run_twomass


def _complete(words: str, env: dict | None = None) -> list[str]:
    n = len(words.split()) - (0 if words.endswith(" ") else 1)
    res = run_twomass(env={"_TWOMASS_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": str(n), **(env or {})})
    return res.stdout.split()


@pytest.mark.slow  # 2 s of shell-completion processes on 2 cores: CI runs it
def test_protocols_controllers_and_run_ids_complete(tmp_path):
    assert _complete("twomass run tr") == ["tracking"]
    assert _complete("twomass run ") == ["tracking", "disturbance"]
    assert _complete("twomass run tracking --controller h") == ["hinf"]
    assert _complete("twomass design --controller ") == ["fo", "hinf", "all"]
    a = open_archive(tmp_path / "a", create=True)
    ids = []
    for rep in (1, 2):
        with a.begin_run({"protocol": "tracking", "controller": "fo", "delay_factor": 1.0, "repetition": rep}) as w:
            w.append({"k": np.arange(3), "t_s": np.arange(3) * 2e-4})
        ids.append(w.run_id)
    assert _complete(f"twomass archive show --archive {a.root} ") == sorted(ids)
    assert _complete(f"twomass archive show --archive {a.root} {ids[1][:-3]}") == [ids[1]]
    assert _complete("twomass archive show ", env={"TWOMASS_ARCHIVE": str(tmp_path / "none")}) == []  # no archive: nothing
