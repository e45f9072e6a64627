"""``siloquake respond`` end to end through ``agent.cli.main`` on temporary CSVs."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from agent import cli
from tests.closed_forms import exact_linear_mass, exact_sdof

K_MODEL = 4.55e6  # thesis Table 6-2
M_STAT = 175.0


def _write(path, rows, header="time_s,ore_mass_kg,force_n"):
    with open(path, "w") as fh:
        fh.write(header + "\n")
        for r in rows:
            fh.write(",".join(str(x) for x in r) + "\n")
    return path


def _read_out(path):
    with open(path) as fh:
        reader = csv.reader(fh)
        header = next(reader)
        data = np.array([[float(x) for x in row] for row in reader])
    return header, data


def test_constant_mass_harmonic_force_matches_exact(tmp_path):
    fs = 2400.0
    t = np.arange(0.0, 2.0, 1 / fs)
    ore = np.full(t.size, 2500.0)
    omega = 2 * np.pi * 3.0
    f = 1500.0 * np.sin(omega * t)
    inp = _write(tmp_path / "in.csv", zip(t, ore, f, strict=True))
    out = tmp_path / "out.csv"
    rc = cli.main([
        "respond", "--input", str(inp), "--stationary-mass", "175", "--stiffness", "4550000",
        "--damping-ratio", "0.02", "--y0", "2e-4", "--v0", "0.01", "--output", str(out),
    ])  # fmt: skip
    assert rc == 0
    header, data = _read_out(out)
    assert header == ["time_s", "displacement_m", "velocity_m_s", "acceleration_m_s2"]
    y, v, a = exact_sdof(t, M_STAT + 2500.0, K_MODEL, 0.02, 2e-4, 0.01, 1500.0, omega)
    np.testing.assert_allclose(data[:, 0], t, rtol=0, atol=1e-9)
    for col, ref in ((1, y), (2, v), (3, a)):
        assert np.max(np.abs(data[:, col] - ref)) < 3e-3 * np.max(np.abs(ref))


@pytest.mark.parametrize("form", ["thesis", "momentum"])
def test_linear_discharge_free_vibration_matches_bessel(tmp_path, form):
    fs = 4800.0
    mu = 100.0  # kg/s, 2.5 t in 25 s (model bin, 400 mm opening)
    t = np.arange(0.0, 20.0, 1 / fs)
    ore = 2500.0 - mu * t
    inp = _write(tmp_path / "in.csv", zip(t, ore, np.zeros(t.size), strict=True))
    out = tmp_path / "out.csv"
    rc = cli.main([
        "respond", "--input", str(inp), "--stationary-mass", "175", "--stiffness", "4550000",
        "--damping-ratio", "0", "--y0", "1e-3", "--form", form, "--output", str(out),
    ])  # fmt: skip
    assert rc == 0
    _, data = _read_out(out)
    y, v = exact_linear_mass(t, M_STAT + 2500.0, mu, K_MODEL, 1e-3, 0.0, form)
    assert np.max(np.abs(data[:, 1] - y)) < 0.02 * np.max(np.abs(y))
    assert np.max(np.abs(data[:, 2] - v)) < 0.02 * np.max(np.abs(v))


def test_what_if_variants_are_reruns_with_scaled_parameters(tmp_path, capsys):
    rng = np.random.default_rng(0)
    fs = 2400.0
    t = np.arange(0.0, 10.0, 1 / fs)
    ore = np.clip(2500.0 - 150.0 * t, 0.0, None)
    f = rng.normal(0.0, 400.0, t.size)
    inp = _write(tmp_path / "in.csv", zip(t, ore, f, strict=True))
    base = [
        "respond", "--input", str(inp), "--stiffness", "4550000", "--damping-ratio", "0.02",
    ]  # fmt: skip
    wi = tmp_path / "whatif.csv"
    rc = cli.main(base + [
        "--stationary-mass", "175", "--output", str(tmp_path / "o.csv"),
        "--scale-mass", "10", "--scale-stiffness", "10", "--scale-damping", "5", "2",
        "--whatif-output", str(wi),
    ])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "stationary mass x10" in printed and "damping ratio x2" in printed
    with open(wi) as fh:
        rows = list(csv.DictReader(fh))
    assert [r["variant"] for r in rows] == [
        "baseline", "stationary mass x10", "damping ratio x5", "damping ratio x2", "stiffness x10",
    ]  # fmt: skip
    # the x10 stationary-mass variant equals an independent run with 1750 kg
    rc = cli.main(base + ["--stationary-mass", "1750", "--output", str(tmp_path / "o10.csv")])
    assert rc == 0
    _, d10 = _read_out(tmp_path / "o10.csv")
    _, d1 = _read_out(tmp_path / "o.csv")
    assert float(rows[1]["peak_acceleration_m_s2"]) == pytest.approx(
        np.max(np.abs(d10[:, 3])), rel=1e-5
    )
    assert float(rows[0]["rms_acceleration_m_s2"]) == pytest.approx(
        np.sqrt(np.mean(d1[:, 3] ** 2)), rel=1e-5
    )
    assert float(rows[1]["stationary_mass_kg"]) == 1750.0
    # thesis 6.7: heavier stationary mass lowers the response to the same force
    assert float(rows[1]["rms_ratio"]) < 0.8


@pytest.mark.parametrize(
    "content, expect",
    [
        ("time_s,force_n\n0,0\n1,0\n", "missing column(s) ore_mass_kg"),
        ("", "empty"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,1,0\n0.1,1,0\n", "line 4: time_s"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.2,1,0\n0.1,1,0\n", "line 4: time_s"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,nan,0\n0.2,1,0\n", "line 3: ore_mass_kg"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,1,inf\n", "line 3: force_n"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,1,0\n0.2,-5,0\n", "line 4: ore_mass_kg = -5"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,abc,0\n", "line 3: ore_mass_kg = 'abc'"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n0.1,1\n", "line 3: 2 field"),
        ("time_s,ore_mass_kg,force_n\n0,1,0\n", "at least two"),
    ],
)
def test_bad_csv_gives_clear_error_naming_the_row(tmp_path, capsys, content, expect):
    inp = tmp_path / "bad.csv"
    inp.write_text(content)
    out = tmp_path / "out.csv"
    rc = cli.main([
        "respond", "--input", str(inp), "--stationary-mass", "175", "--stiffness", "4550000",
        "--damping-ratio", "0.02", "--output", str(out),
    ])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert expect in err
    assert not out.exists()


def test_missing_file_and_bad_option(tmp_path, capsys):
    rc = cli.main([
        "respond", "--input", str(tmp_path / "nope.csv"), "--stationary-mass", "175",
        "--stiffness", "1e6", "--damping-ratio", "0.02", "--output", str(tmp_path / "o.csv"),
    ])  # fmt: skip
    assert rc == 2
    assert "cannot open" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main([
            "respond", "--input", "x.csv", "--stationary-mass", "-1", "--stiffness", "1e6",
            "--damping-ratio", "0.02", "--output", "o.csv",
        ])  # fmt: skip
