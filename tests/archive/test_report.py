"""`servotune report`: a self-contained HTML page with the plots, PNGs, and the hint
when matplotlib is missing."""

from __future__ import annotations

import base64
import re
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.archive.factory import PAPER, write_tune_run
from tuner.archive import RunWriter, read_run
from tuner.cli import run
from tuner.report import Frf, crossovers, key_numbers

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_report_html_embeds_every_plot_and_the_numbers(
    archive: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_tune_run(archive)
    out, pngs = tmp_path / "report.html", tmp_path / "png"
    argv = ["report", path.stem, "--out", str(out), "--png-dir", str(pngs)]
    assert run([*argv, "--archive", str(archive)]) == 0
    assert "and 4 PNGs" in capsys.readouterr().out
    page = out.read_text()
    images = re.findall(r'src="data:image/png;base64,([^"]+)"', page)
    assert len(images) == 4  # FRF, compensator, loop, step
    assert all(base64.b64decode(i).startswith(PNG_MAGIC) for i in images)
    assert 'src="http' not in page and "<script" not in page  # self-contained
    for title in ("FRF, coherence and fitted model", "Compensator", "margins", "step"):
        assert title in page
    assert f"{PAPER.resonance_hz:.6g}" in page  # identify.resonance_hz in the table
    assert "verify.gain_margin_db" in page
    written = sorted(p.name for p in pngs.iterdir())
    assert written == sorted(
        f"{path.stem}-{n}.png" for n in ("frf", "compensator", "loop", "capture-step")
    )
    assert all((pngs / n).read_bytes().startswith(PNG_MAGIC) for n in written)


def test_report_of_a_run_without_plots_still_has_the_table(archive: Path, tmp_path: Path) -> None:
    with RunWriter.create(archive, "apply", 1, []) as writer:
        writer.write_result("apply", {"compensator": "notch", "notch": {"K1": 0.5}})
    out = tmp_path / "r.html"
    assert run(["report", str(writer.path), "--out", str(out)]) == 0
    page = out.read_text()
    assert "data:image/png" not in page
    assert "apply.notch.K1" in page and "no frequency responses" in page


def test_report_without_matplotlib_says_how_to_install(
    archive: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    path = write_tune_run(archive)
    for name in [m for m in sys.modules if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    out = tmp_path / "r.html"
    assert run(["report", str(path), "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        "error: servotune report needs matplotlib: pip install 'servotune[plot]'\n"
    )
    assert not out.exists()


def test_crossovers_of_a_known_loop() -> None:
    # L = k / (s (1 + s/a)^2): |L| = 1 and the -180 deg crossing have closed forms.
    freq = np.geomspace(1.0, 2000.0, 4000)
    s = 2j * np.pi * freq
    a, k = 2000.0, 400.0
    loop = Frf(freq, k / (s * (1 + s / a) ** 2))
    gain_xo, phase_xo = crossovers(loop)
    assert phase_xo == pytest.approx(a / (2 * np.pi), rel=1e-3)
    assert gain_xo is not None
    assert abs(k / (2j * np.pi * gain_xo * (1 + 2j * np.pi * gain_xo / a) ** 2)) == pytest.approx(
        1.0, rel=1e-3
    )


def test_key_numbers_leave_out_arrays(archive: Path) -> None:
    rows = dict(key_numbers(read_run(write_tune_run(archive))))
    assert rows["apply.compensator"] == "fir"
    assert "identify.frf.freq_hz" not in rows
    assert rows["identify.resonance_ci_hz"].count(",") == 1
