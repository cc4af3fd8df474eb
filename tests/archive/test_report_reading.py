"""The report as a person reads it: verdict first, the numbers that matter with units,
plots that mark what they show, the full table last and folded, overlays of runs, and
the page rendered in a headless Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.archive.factory import PAPER, SAMPLE_PERIOD_S, frf_obj, write_tune_run
from tuner.archive import RunWriter, read_run
from tuner.cli import run
from tuner.report import Frf, all_crossings, headlines, key_numbers, verdict
from tuner.report.plots import compensator_grid

pytest.importorskip("matplotlib")


def _write_failed_verify(archive: Path) -> Path:
    """A verify run that failed, with an apply's writes (object indices) and booleans."""
    with RunWriter.create(archive, "verify", 3, ["servotune", "verify"]) as run:
        run.write_result(
            "apply",
            {
                "compensator": "fir",
                "fir_delay_s": PAPER.t_osc_s / 2,
                "stored": False,
                "writes": [
                    {"name": "fir_delay_s", "index": 0x2101, "subindex": 1, "old": 0.0,
                     "new": PAPER.t_osc_s / 2},
                ],
            },
        )  # fmt: skip
        run.write_result(
            "verify",
            {
                "passed": False,
                "compensator": "fir",
                "gain_margin_db": 4.2,
                "measured": {"gain_margin_db": 3.9, "phase_margin_deg": 51.0},
                "phase_margin_deg": 50.0,
                "resolution_limited": True,
                "limits": {"min_gm_db": 8.0, "min_pm_deg": 45.0},
                "reasons": ["the measured gain margin 3.9 dB is below 8 dB"],
            },
        )
        run.close("failed", 1)
    return run.path


def test_the_page_leads_with_the_verdict_and_folds_the_raw_table(
    archive: Path, tmp_path: Path
) -> None:
    path = write_tune_run(archive)
    out = tmp_path / "r.html"
    assert run(["report", str(path), "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    banner = page.index('id="verdict"')
    assert banner < page.index("<img") < page.index("<details>")
    assert 'class="banner passed"' in page and "PASSED" in page
    numbers = page[banner : page.index("<img")]
    # The resonance with its interval and unit, and what it means.
    assert f"{PAPER.resonance_hz:.1f} Hz (95 % interval" in numbers
    assert "swing against each other" in numbers
    assert "measured" not in numbers.split("Gain margin")[0]  # margins come after
    assert "GM" not in numbers and "Gain margin" in numbers and "11.0 dB" in numbers
    # Printed: a print style sheet; self-contained: nothing fetched.
    assert "@media print" in page
    assert "http://" not in page and "https://" not in page and "<script" not in page


def test_a_failed_run_says_why_first_and_the_table_reads_like_the_drive(
    archive: Path, tmp_path: Path
) -> None:
    path = _write_failed_verify(archive)
    out = tmp_path / "failed.html"
    assert run(["report", str(path), "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    assert 'class="banner failed"' in page
    head = page[: page.index("<details>")]
    assert "FAILED" in head and "3.9 dB is below 8 dB" in head
    table = dict(key_numbers(read_run(path)))
    assert table["apply.writes[0].index"] == "0x2101"  # not 8449
    assert table["apply.writes[0].subindex"] == "1"
    assert table["verify.resolution_limited"] == "yes" and table["apply.stored"] == "no"
    assert table["verify.gain_margin_db"] == "4.2 dB"
    assert table["apply.fir_delay_s"].endswith(" s")
    assert "True" not in page and "False" not in page


def test_notes_say_where_a_curve_is_another_quantity_or_the_speed_quantum(
    archive: Path, tmp_path: Path
) -> None:
    freq = np.geomspace(5.0, 450.0, 200)
    plant = PAPER.motor_speed_tf(2j * np.pi * freq)
    quantum = 0.15
    t = np.arange(600) * SAMPLE_PERIOD_S
    dip = np.where(t > 0.1, -1.2 * np.exp(-(t - 0.1) / 0.05), 0.0)
    speed = 10.0 + quantum * np.round(dip / quantum)  # what a coarse encoder reports
    with RunWriter.create(archive, "verify", 1, ["servotune", "verify"]) as writer:
        writer.write_result(
            "identify",
            {
                "frf": frf_obj(freq, plant / (1 + 0.5 * plant)),  # a closed-loop estimate
                "closed_loop": True,
                "model": {"jm": PAPER.jm, "jl": PAPER.jl, "ks": PAPER.ks, "kv": PAPER.kv},
                "resonance_hz": PAPER.resonance_hz,
            },
        )
        writer.write_result(
            "verify",
            {"passed": True, "speed_quantum_rad_s": quantum, "load_step": {"peak_deviation": 1.2}},
        )
        writer.write_capture(
            "load_step", {"t_s": t, "speed_rad_s": speed}, SAMPLE_PERIOD_S, {"step_index": 100}
        )
    out = tmp_path / "notes.html"
    assert run(["report", str(writer.path), "--out", str(out)]) == 0
    page = " ".join(out.read_text(encoding="utf-8").split())
    assert "the model is the plant alone, so its peak is higher" in page
    assert "steps of 0.15 rad/s" in page and "dominated by that quantum" in page


def test_headlines_carry_units_and_a_sentence_each(archive: Path) -> None:
    data = read_run(write_tune_run(archive))
    rows = {h.label: h for h in headlines(data)}
    assert {"Resonance", "Antiresonance", "Compensator", "Gain margin", "Phase margin"} <= set(rows)
    assert rows["Compensator"].value.startswith("FIR 0.5 + 0.5 z^-n, delay ")
    assert f"{1 / PAPER.t_osc_s:.1f} Hz" in rows["Compensator"].meaning  # first FIR zero
    assert rows["Phase margin"].value == "not measured, model 60.0 deg"
    for h in rows.values():
        assert h.meaning.endswith(".") and len(h.meaning.split()) >= 6
    assert verdict(data).kind == "passed"


def test_several_runs_are_overlaid_on_one_page(archive: Path, tmp_path: Path) -> None:
    first = write_tune_run(archive, seed=0)
    second = write_tune_run(archive, node=2, seed=1)
    out, pngs = tmp_path / "both.html", tmp_path / "png"
    assert run(["report", str(first), str(second), "--out", str(out), "--png-dir", str(pngs)]) == 0
    page = out.read_text(encoding="utf-8")
    assert "2 runs compared" in page
    for path in (first, second):
        assert page.count(read_run(path).name) >= 2  # its banner and its table
    assert page.count('id="verdict"') == 2
    assert sorted(p.name for p in pngs.iterdir()) == [
        "overlay-frf.png",
        "overlay-loop.png",
        "overlay-step.png",
    ]


def test_a_tune_run_shows_the_loop_before_and_after(archive: Path, tmp_path: Path) -> None:
    out = tmp_path / "t.html"
    assert run(["report", str(write_tune_run(archive)), "--out", str(out)]) == 0
    page = out.read_text(encoding="utf-8")
    assert "0 dB crossings (circles)" in page and "-180 deg crossings (squares)" in page


def test_every_crossing_of_a_loop_with_a_resonance_is_found() -> None:
    # An integrator whose 0 dB line a resonant peak crosses twice more: three crossings.
    f = np.geomspace(1.0, 1000.0, 4000)
    s = 2j * np.pi * f
    wn, zeta = 2 * np.pi * 200.0, 0.02
    loop = Frf(f, (2 * np.pi * 50.0 / s) * wn**2 / (s**2 + 2 * zeta * wn * s + wn**2))
    xs = all_crossings(loop)
    assert len(xs.gain_hz) == 3
    assert 50.0 < xs.gain_hz[0] < 60.0  # the integrator's, lifted a little by the peak
    assert xs.gain_hz[1] < 200.0 < xs.gain_hz[2]
    for hz in xs.gain_hz:
        assert abs(np.interp(hz, f, np.abs(loop.value))) == pytest.approx(1.0, rel=0.02)
    # Phase -180 deg is crossed once, at the resonance (integrator -90 plus pole pair -90).
    assert len(xs.phase_hz) == 1 and xs.phase_hz[0] == pytest.approx(200.0, rel=0.01)


def test_the_compensator_grid_resolves_the_fir_zeros() -> None:
    delay_s = PAPER.t_osc_s / 2
    fine = compensator_grid(1.0, 500.0, delay_s)
    coarse = np.geomspace(1.0, 500.0, 400)

    def deepest_db(f: np.ndarray) -> float:
        return float(np.min(20 * np.log10(np.abs(0.5 + 0.5 * np.exp(-2j * np.pi * f * delay_s)))))

    assert deepest_db(fine) < -100.0  # the zero itself is on the grid
    assert deepest_db(fine) < deepest_db(coarse) - 40.0  # a plain grid steps over it


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def _rows_not_white(png: Path) -> np.ndarray:
    from matplotlib.image import imread

    img = imread(str(png))[..., :3]
    return np.flatnonzero(np.any(img < 0.97, axis=(1, 2)))


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (apt-get install chromium)")
def test_the_page_rendered_in_chromium_shows_the_verdict_in_the_first_screenful(
    archive: Path, tmp_path: Path
) -> None:
    out = tmp_path / "page.html"
    assert run(["report", str(write_tune_run(archive)), "--out", str(out)]) == 0
    chromium = _chromium()
    assert chromium is not None

    def shoot(name: str, height_px: int) -> Path:
        png = tmp_path / name
        subprocess.run(
            [
                chromium, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                f"--window-size=1200,{height_px}", f"--screenshot={png}", out.as_uri(),
            ],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
        return png

    first = shoot("first.png", 900)
    from matplotlib.image import imread

    img = imread(str(first))[..., :3]
    # The banner's green background (#e3f4e3) fills a band near the top of the screen.
    green = np.all(np.abs(img - np.array([0xE3, 0xF4, 0xE3]) / 255.0) < 0.02, axis=2)
    band = np.flatnonzero(green.sum(axis=1) > 300)
    assert band.size > 20 and band[0] < 250
    assert _rows_not_white(first)[0] < 100  # the title at the top, not a blank screen
    # The whole page: inked to its end well before the tall window's bottom.
    whole = shoot("whole.png", 9000)
    last_row = _rows_not_white(whole)[-1]
    assert 2500 < last_row < 8000, last_row
    dom = subprocess.run(
        [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom", out.as_uri()],
        check=True, capture_output=True, text=True, timeout=120,
    ).stdout  # fmt: skip
    body = re.sub(r"<head>.*?</head>", "", dom, flags=re.S)
    assert body.index('id="verdict"') < body.index("<figure") < body.index("<details")
