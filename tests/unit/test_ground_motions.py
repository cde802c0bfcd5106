"""AT2 / two-column parsing (including malformed files), resampling, filters, integration."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.signal

from rtho.ground_motions import (
    G,
    GroundMotion,
    RecordFormatError,
    highpass,
    integrate,
    lowpass,
    process,
    read_at2,
    read_record,
    read_two_column,
    resample,
)

AT2_NEW = """PEER NGA STRONG MOTION DATABASE RECORD
Test event, station, 90
ACCELERATION TIME SERIES IN UNITS OF G
NPTS=      7, DT=   .0100 SEC
   .1000000E-01  -.2000000E-01   .3000000E-01   .0000000E+00   .5000000E-01
  -.1000000E+00   .2500000E-01
"""

AT2_OLD = """PACIFIC ENGINEERING AND ANALYSIS STRONG-MOTION DATA
 IMPERIAL VALLEY 05/19/40 0439, EL CENTRO ARRAY #9, 180
 ACCELERATION TIME HISTORY IN G
   7    0.0200    NPTS, DT
   .1000000E-01  -.2000000E-01   .3000000E-01   .0000000E+00   .5000000E-01
  -.1000000E+00   .2500000E-01
"""


def test_read_at2_both_header_forms() -> None:
    for text, dt in [(AT2_NEW, 0.01), (AT2_OLD, 0.02)]:
        gm = read_at2(text)
        assert gm.dt == pytest.approx(dt)
        assert gm.npts == 7
        np.testing.assert_allclose(gm.acc[:3], np.array([0.01, -0.02, 0.03]) * G)
        assert gm.pga == pytest.approx(0.1 * G)


def test_read_at2_malformed_names_the_line() -> None:
    long = AT2_NEW.replace("NPTS=      7", "NPTS=     15").replace(
        "  -.1000000E+00   .2500000E-01\n",
        "  -.1000000E+00   .2500000E-01   .1E-01   .2E-01   .3E-01\n  .1 .2 oops .4 .5\n",
    )
    with pytest.raises(RecordFormatError, match=r"line 7: expected 5 numbers, got 'oops'"):
        read_at2(long)
    bad = AT2_NEW.replace("  -.1000000E+00", "  abc", 1)
    with pytest.raises(RecordFormatError, match=r"line 6: expected 2 numbers, got 'abc' in 'abc"):
        read_at2(bad)
    with pytest.raises(RecordFormatError, match="line 4: NPTS = 8 but 7 values"):
        read_at2(AT2_NEW.replace("NPTS=      7", "NPTS=      8"))
    with pytest.raises(RecordFormatError, match="line 4: expected NPTS and DT"):
        read_at2(AT2_NEW.replace("NPTS=      7, DT=   .0100 SEC", "garbage"))
    with pytest.raises(RecordFormatError, match="line 4: DT must be > 0"):
        read_at2(AT2_NEW.replace(".0100", ".0000"))
    with pytest.raises(RecordFormatError, match="header lines"):
        read_at2("one\ntwo\n")


def test_read_two_column_and_errors(tmp_path: Path) -> None:
    gm = read_two_column("time_s, acc_m_s2\n0.0, 0.1\n0.005, -0.2\n0.01, 0.3\n")
    assert gm.dt == pytest.approx(0.005)
    np.testing.assert_allclose(gm.acc, [0.1, -0.2, 0.3])
    assert gm.description == "time_s, acc_m_s2"
    gm = read_two_column("0 1\n0.01 2\n0.02 3\n")
    assert gm.dt == pytest.approx(0.01) and gm.npts == 3
    with pytest.raises(RecordFormatError, match="line 3: expected 2 numbers"):
        read_two_column("t,a\n0,1\n0.01,x\n")
    with pytest.raises(RecordFormatError, match="line 3: expected 2 numbers"):
        read_two_column("0 1\n0.01 2\n0.02 3 4\n")
    with pytest.raises(RecordFormatError, match="line 4: time step"):
        read_two_column("0 1\n0.01 2\n0.02 3\n0.0301 4\n0.04 5\n")
    with pytest.raises(RecordFormatError, match="at least 2"):
        read_two_column("t,a\n0,1\n")


def test_read_record_dispatches(tmp_path: Path) -> None:
    p1 = tmp_path / "rec.AT2"
    p1.write_text(AT2_NEW)
    p2 = tmp_path / "rec.csv"
    p2.write_text("t,a\n0,1\n0.01,2\n")
    gm1, gm2 = read_record(p1), read_record(str(p2))
    assert gm1.npts == 7 and gm1.name == "rec" and gm1.source == str(p1)
    assert gm2.npts == 2 and gm2.dt == pytest.approx(0.01)
    with pytest.raises(RecordFormatError, match="no such file"):
        read_at2(str(tmp_path / "missing.AT2"))


def test_resample_band_limited_sine() -> None:
    dt = 0.01
    t = np.arange(1001) * dt
    x = np.sin(2 * np.pi * 2.0 * t) * np.hanning(t.size)
    y = resample(x, dt, 1024)
    assert y.size == int(10.0 * 1024) + 1
    t_out = np.arange(y.size) / 1024
    ref = np.sin(2 * np.pi * 2.0 * t_out) * np.interp(t_out, t, np.hanning(t.size))
    assert np.max(np.abs(y - ref)[200:-200]) < 2e-3
    # a non-rational ratio falls back to a spline and still interpolates
    y2 = resample(x, dt, 1000.0 / 3.0 * 1.0001)
    assert np.max(np.abs(y2)) == pytest.approx(np.max(np.abs(x)), rel=1e-2)
    np.testing.assert_array_equal(resample(x, dt, 100), x)


def test_filters_have_butterworth_response() -> None:
    fs = 1024.0
    t = np.arange(int(60 * fs)) / fs
    # high-pass: passes 5 Hz, removes a 0.02 Hz drift, -3 dB at 0.25 Hz (2 poles)
    x = np.sin(2 * np.pi * 5 * t)
    assert np.max(np.abs(highpass(x, fs)[-4096:])) == pytest.approx(1.0, rel=1e-3)
    drift = np.sin(2 * np.pi * 0.02 * t)
    assert np.max(np.abs(highpass(drift, fs)[-20000:])) < 0.01
    x = np.sin(2 * np.pi * 0.25 * t)
    assert np.max(np.abs(highpass(x, fs)[-8192:])) == pytest.approx(1 / np.sqrt(2), rel=2e-2)
    sos = scipy.signal.butter(2, 0.25, btype="highpass", fs=fs, output="sos")
    np.testing.assert_allclose(highpass(drift, fs), scipy.signal.sosfilt(sos, drift))
    # low-pass is zero-phase: a 5 Hz sine keeps its phase; 100 Hz is removed
    x = np.sin(2 * np.pi * 5 * t)
    gain = 1.0 / (1.0 + (5.0 / 20.0) ** 4)  # |H|² of a 2-pole Butterworth, applied twice
    np.testing.assert_allclose(lowpass(x, fs)[2000:-2000], gain * x[2000:-2000], atol=1e-4)
    assert np.max(np.abs(lowpass(np.sin(2 * np.pi * 100 * t), fs)[2000:-2000])) < 0.05
    with pytest.raises(ValueError, match="cut-off"):
        lowpass(x, 30.0)


def test_process_and_integrate() -> None:
    gm = GroundMotion("x", 0.01, np.sin(2 * np.pi * 1.0 * np.arange(2000) * 0.01), "t", "d")
    out = process(gm, 0.5, 1024)
    assert out.size == int(19.99 * 1024) + 1
    # steady state after the causal high-pass transient: the 1 Hz sine scaled by 0.5
    assert np.max(np.abs(out[-4096:])) == pytest.approx(0.5, rel=0.01)
    with pytest.raises(ValueError, match="scale"):
        process(gm, -1.0, 1024)
    dt = 1e-3
    t = np.arange(5001) * dt
    vel, disp = integrate(np.full(t.size, 2.0), dt)
    np.testing.assert_allclose(vel, 2.0 * t, atol=1e-12)
    np.testing.assert_allclose(disp, t**2, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_lowpass_peaks_is_bit_identical_to_filtering(order: int) -> None:
    """The compiled peak-of-the-low-pass equals np.max(np.abs(lowpass(...))) exactly."""
    from rtho.ground_motions import lowpass_peaks

    rng = np.random.default_rng(order)
    for rows, n, rate in ((1, 2, 1024), (3, 11, 256), (5, 3000, 1024), (6, 4000, 4096)):
        x = rng.standard_normal((rows, n)) * 3.0
        x[:, : n // 3] += 5.0 * np.sin(np.arange(n // 3))
        ref = np.max(np.abs(lowpass(x, rate, order=order)), axis=-1)
        assert np.array_equal(lowpass_peaks(x, rate, order=order), ref), (rows, n, rate)
    x = rng.standard_normal((3, 500))
    x[1, 100], x[2, 7] = np.nan, np.inf
    peaks = lowpass_peaks(x, 1024)
    assert np.isfinite(peaks[0]) and np.isnan(peaks[1]) and np.isnan(peaks[2])
    with pytest.raises(ValueError):
        lowpass_peaks(np.zeros((2, 1)), 1024)


def test_process_cache_is_keyed_on_content_and_returns_copies() -> None:
    """process() caches per (record content, scale, rate) but behaves as if it did not."""
    from rtho import ground_motions as gmod

    rng = np.random.default_rng(7)
    gm = GroundMotion("x", 0.01, rng.standard_normal(900))

    def uncached(g: GroundMotion, scale: float, rate: int) -> np.ndarray:
        return highpass(resample(g.acc, g.dt, rate) * scale, rate)

    first = process(gm, 0.3, 1024)
    assert np.array_equal(first, uncached(gm, 0.3, 1024))
    first[:] = 0.0  # callers may modify what they get
    again = process(gm, 0.3, 1024)
    assert np.array_equal(again, uncached(gm, 0.3, 1024))
    assert not np.shares_memory(again, process(gm, 0.3, 1024))
    assert np.array_equal(process(gm, 0.5, 1024), uncached(gm, 0.5, 1024))
    assert np.array_equal(process(gm, 0.3, 512), uncached(gm, 0.3, 512))
    gm.acc[10] += 1.0  # same object, new content: a new entry
    assert np.array_equal(process(gm, 0.3, 1024), uncached(gm, 0.3, 1024))
    for k in range(gmod.PROCESS_CACHE_SIZE + 5):
        process(gm, 0.1 + 0.01 * k, 256)
    assert len(gmod._PROCESSED) <= gmod.PROCESS_CACHE_SIZE
