"""``twomass design`` end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from .conftest import assert_one_line_error


def _not_blank(png) -> bool:
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    return img.std() > 0.02


@pytest.mark.slow  # measured >= 5 s on 2 cores; CI runs it
def test_design_json_shape_and_files(cli, tmp_path):
    code, out, err = cli("design", "--out", tmp_path / "d", "--plots", tmp_path / "p", "--json")
    assert code == 0, err
    doc = json.loads(out)
    plant = doc["plant"]
    for key in ("omega0_rad_s", "zeta0", "tau_n_s", "u_d_V", "poles", "zeros"):
        assert key in plant
    assert plant["omega0_rad_s"] == pytest.approx(16.346, abs=1e-3)
    assert len(plant["poles"]) == 4 and all(len(p) == 2 for p in plant["poles"])
    for name in ("fo", "hinf"):
        c = doc["controllers"][name]
        for key in ("order", "crossover_rad_s", "phase_margin_deg", "gain_margin", "delay_margin_s",
                    "syd_hinf_norm", "zeros", "poles", "gain", "file"):
            assert key in c, key
        assert c["order"] == 7
        assert json.loads(Path(c["file"]).read_text())["name"] == name
        assert set(c["paper"]) >= {"crossover_rad_s", "phase_margin_deg", "gain_margin"}
        assert c["printed"]["crossover_rad_s"] == pytest.approx(c["paper"]["crossover_rad_s"], abs=0.01)
    figs = doc["figures"]
    assert len(figs) == 6
    for f in figs:
        if f.endswith(".png"):
            assert _not_blank(f), f
        else:
            assert Path(f).read_bytes()[:4] == b"%PDF"


def test_design_single_controller_human_output(cli, tmp_path):
    code, out, err = cli("design", "--controller", "fo", "--out", tmp_path)
    assert code == 0, err
    assert "C_FO" in out and "designed here" in out and "C_inf" not in out


def test_design_unknown_controller(cli, tmp_path):
    code, _out, err = cli("design", "--controller", "pid", "--out", tmp_path)
    assert code == 2
    assert_one_line_error(err)


def test_design_follows_the_config(cli, tmp_path):
    f = tmp_path / "stiff.toml"
    f.write_text("[plant]\nk = 250.0\n")
    code, out, _ = cli("--config", f, "design", "--controller", "fo", "--out", tmp_path / "d", "--json")
    assert code == 0
    doc = json.loads(out)
    w0 = doc["plant"]["omega0_rad_s"]
    assert w0 > 18
    zeros = np.array(doc["controllers"]["fo"]["zeros"])
    notch = zeros[np.abs(zeros[:, 1]) > 1]
    assert np.abs(notch[:, 1]) == pytest.approx([w0, w0], rel=1e-6)
