"""Sensor tables of the three set-ups: accelerometers, load cells and the tray, with placement.

Three layouts (``Scenario.layout``; docs/simulator.md "Set-ups" says which serial is where and
why):

- ``monitoring`` (default, every scenario before issue 14 item 6): a bin in service, 16 PCB
  393B04 on four NI-9234, 4 load cells on an MX840A and the tray; described below.
- ``spectrum`` (thesis 4.4, Table 4-2): the 16 accelerometers, 8 on the hopper and 8 on the
  frame, no load cells (the silo was welded to its frame; the legs, brackets and cells came with
  4.5), 2048 S/s; the tray on its own AJIK6 logger at 10 S/s.
- ``eom`` (thesis 4.5, Table 4-3): 4 load cells, 4 accelerometers under the brackets beside them,
  4 on the frame (lateral), 2 on the hopper, every logger at 2400 S/s.

Placement follows thesis 4.4/4.5 in words (the figures are not in the text): 8 accelerometers on
the bin (lower hopper near the outlet, the lower/upper hopper intersection, the cylinder) and 8 on
the support frame: 4 vertical ones under the brackets beside the four load cells (used for the
equation of motion, 4.5/6.3) and 4 lateral ones on the columns (4.5: "to measure the lateral
movements"); three directions overall. The serial numbers are those of Table 5-2; which serial sat
where is not stated in the text, the assignment below is ours. Positions are in bin coordinates
(m): origin at the outlet centre, z up. Vertical channels ("z") read positive DOWNWARD like the
simulator's vertical truth (so the EOM accelerometers read +acc of Eq 6-7).

Each accelerometer also gets a row of modal participation factors (how much of each global-mode
relative acceleration it sees), derived from its place:
- bin points move rigidly with the bin: vertical 1, lateral 1 + rocking, torsion -p_y / +p_x, plus
  the local lower-hopper wall mode (hopper points only);
- frame points: the four brackets beside the load cells move with the support deflection
  (vertical 1 + rocking); column points sway with the column shape (height fraction);
- rocking: the lateral spring force k_x x acting ``rocking_height_m`` below the lateral inertia
  tilts the bin on its supports by psi = rho_x x, rho_x = k_x h_r / (k_z a^2) (1/m).
Every channel also sees the ground acceleration along its axis (absolute accelerations).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.constants import GRAVITY_M_S2 as G
from drivers.scenarios import Scenario


@dataclass(frozen=True)
class SensorSpec:
    """One measured channel and everything needed to interpret it."""

    channel_id: str  # "SN44328", "LC1", "TRAY"
    source: str  # "ni" or "hbm"
    quantity: str  # "accel", "force", "tray_mass"
    unit: str  # "m/s^2", "N", "kg"
    device_id: str  # e.g. "NI-9234-M1", "MX840A-1"
    sensor_model: str  # "PCB 393B04", "HBM RSCC3/5T", "HBM AGX-1 beams"
    sensor_serial: str
    location: str  # "hopper", "frame", "leg", "tray"
    position_m: tuple[float, float, float]  # bin coordinates, origin at outlet centre, z up
    direction: str  # "x", "y", "z" (z: vertical, positive downward)
    sensitivity: float  # V per SI unit (accel: 0.102 V/(m/s^2)); 0 if n/a
    sensitivity_unit: str  # "V/(m/s^2)", "(mV/V)/N", "n/a"
    range_min: float  # SI units
    range_max: float
    daq_module: str
    daq_slot: int
    daq_channel: int
    highpass_corners_hz: tuple[float, ...]  # first-order AC-coupling stages, () for DC
    noise_rms: float  # SI
    beside_load_cell: str | None  # "LC1".."LC4" for the 4 EOM accelerometers, else None


@dataclass(frozen=True)
class _Mount:
    serial: str
    location: str  # "hopper" or "frame"
    where: str  # "lower_hopper", "intersection", "cylinder", "bracket", "platform", "column"
    direction: str
    quadrant: str  # "+x", "-x", "+y", "-y" (bin points) or "+x+y", ... (frame)
    beside: str | None = None


_MOUNTS: tuple[_Mount, ...] = (
    _Mount("SN44327", "hopper", "lower_hopper", "z", "+x"),
    _Mount("SN44328", "hopper", "lower_hopper", "x", "+x"),
    _Mount("SN44329", "hopper", "lower_hopper", "y", "+y"),
    _Mount("SN44330", "hopper", "intersection", "z", "-x"),
    _Mount("SN44331", "hopper", "intersection", "x", "-y"),
    _Mount("SN44337", "hopper", "intersection", "y", "+x"),
    _Mount("SN44338", "hopper", "cylinder", "x", "+x"),
    _Mount("SN44339", "hopper", "cylinder", "z", "+y"),
    _Mount("SN44341", "frame", "bracket", "z", "+x+y", "LC1"),
    _Mount("SN44342", "frame", "bracket", "z", "-x+y", "LC2"),
    _Mount("SN44343", "frame", "bracket", "z", "-x-y", "LC3"),
    _Mount("SN44344", "frame", "bracket", "z", "+x-y", "LC4"),
    _Mount("SN44345", "frame", "column", "x", "+x+y"),
    _Mount("SN44346", "frame", "column", "y", "-x+y"),
    _Mount("SN44437", "frame", "column", "x", "-x-y"),
    _Mount("SN44438", "frame", "column", "y", "+x-y"),
)

ACCEL_SERIALS: tuple[str, ...] = tuple(m.serial for m in _MOUNTS)
LOAD_CELL_IDS: tuple[str, ...] = ("LC1", "LC2", "LC3", "LC4")

# Spectrum tests (4.4): the same 16 serials; with no legs, brackets or load cells yet (4.5 added
# them) the four vertical frame channels sit on the platform beams where the bin is welded on:
# they move with the support deflection as the brackets do, beside no load cell.
_SPECTRUM_MOUNTS: tuple[_Mount, ...] = tuple(
    _Mount(m.serial, m.location, "platform", m.direction, m.quadrant) if m.where == "bracket" else m
    for m in _MOUNTS
)
# EOM tests (4.5): the four under the brackets beside LC1..LC4 (Figure 4-21), the four lateral
# frame channels (Figures 4-22/4-23: "to measure the lateral movements") and two vertical hopper
# channels, lower hopper and lower/upper hopper intersection (Figure 4-24: "the difference in
# amplitudes"; vertical like the EOM, so the difference is the local wall mode's).
_EOM_SERIALS = ("SN44341", "SN44342", "SN44343", "SN44344",
                "SN44345", "SN44346", "SN44437", "SN44438", "SN44327", "SN44330")  # fmt: skip
_EOM_MOUNTS: tuple[_Mount, ...] = tuple(
    next(m for m in _MOUNTS if m.serial == sn) for sn in _EOM_SERIALS
)
LAYOUTS: dict[str, tuple[_Mount, ...]] = {
    "monitoring": _MOUNTS,
    "spectrum": _SPECTRUM_MOUNTS,
    "eom": _EOM_MOUNTS,
}
# layouts whose bin stands on the four load cells
_WITH_LOAD_CELLS = ("monitoring", "eom")


def _mounts(s: Scenario) -> tuple[_Mount, ...]:
    return LAYOUTS[s.layout]


def load_cell_ids(s: Scenario) -> tuple[str, ...]:
    """LC1..LC4 when the scenario's layout has load cells, else ()."""
    return LOAD_CELL_IDS if s.layout in _WITH_LOAD_CELLS else ()


_LC_SIGNS = ((1, 1), (-1, 1), (-1, -1), (1, -1))  # LC1..LC4 quadrants (x, y)

# local lower-hopper wall participation (vertical, radial) by mounting place
_LOCAL = {"lower_hopper": (1.0, 0.6), "intersection": (0.5, 0.3)}
_Z_FRACTION = {"lower_hopper": 0.2, "intersection": 0.45}


def _quad_signs(quadrant: str) -> tuple[float, float]:
    sx = 1.0 if "+x" in quadrant else (-1.0 if "-x" in quadrant else 0.0)
    sy = 1.0 if "+y" in quadrant else (-1.0 if "-y" in quadrant else 0.0)
    return sx, sy


def _position(m: _Mount, s: Scenario) -> tuple[float, float, float]:
    b = s.bin
    r_out, r_cyl = b.outlet_diameter_m / 2.0, b.cylinder_diameter_m / 2.0
    sx, sy = _quad_signs(m.quadrant)
    if m.where in _Z_FRACTION:
        z = _Z_FRACTION[m.where] * b.hopper_height_m
        r = r_out + (r_cyl - r_out) * z / b.hopper_height_m
        return (sx * r, sy * r, z)
    if m.where == "cylinder":
        z = b.support_z_m + 0.25 * b.cylinder_height_m
        return (sx * r_cyl, sy * r_cyl, z)
    if m.where in ("bracket", "platform"):
        a = b.leg_half_spacing_m
        return (sx * a, sy * a, b.support_z_m - 0.1 * b.scale)
    # column, at 60 % of the column height
    c = b.column_half_spacing_m
    return (sx * c, sy * c, b.floor_z_m + 0.6 * (b.support_z_m - b.floor_z_m))


def load_cell_positions(s: Scenario) -> np.ndarray:
    """(4, 3) positions (m) of LC1..LC4 (legs at (+-a, +-a) on the support plane)."""
    a, z = s.bin.leg_half_spacing_m, s.bin.support_z_m
    return np.array([(sx * a, sy * a, z) for sx, sy in _LC_SIGNS], dtype=np.float64)


def rocking_coefficients(s: Scenario) -> tuple[float, float]:
    """(rho_x, rho_y) (1/m): bin tilt per metre of lateral sway, k_l h_r / (k_z a^2)."""
    st, b = s.structure, s.bin
    a2 = b.leg_half_spacing_m**2
    return (
        st.lateral_ratio_x * b.rocking_height_m / a2,
        st.lateral_ratio_y * b.rocking_height_m / a2,
    )


def accel_participation(s: Scenario) -> np.ndarray:
    """(n_accel, 5) participation of each accelerometer in the relative DOF accelerations
    [vertical u'', lateral x'', lateral y'', torsion th'' (rad/s^2), local hopper q'']."""
    rho_x, rho_y = rocking_coefficients(s)
    b = s.bin
    mounts = _mounts(s)
    out = np.zeros((len(mounts), 5))
    for i, m in enumerate(mounts):
        px, py, pz = _position(m, s)
        lz, lr = _LOCAL.get(m.where, (0.0, 0.0))
        az = math.atan2(py, px)
        if m.location == "hopper" or m.where in ("bracket", "platform"):
            if m.direction == "z":
                out[i] = (1.0, rho_x * px, rho_y * py, 0.0, lz)
            elif m.direction == "x":
                out[i] = (0.0, 1.0 + rho_x * (pz - b.support_z_m), 0.0, -py, lr * math.cos(az))
            else:
                out[i] = (0.0, 0.0, 1.0 + rho_y * (pz - b.support_z_m), px, lr * math.sin(az))
        else:  # column: sway shape = height fraction
            r = (pz - b.floor_z_m) / (b.support_z_m - b.floor_z_m)
            if m.direction == "z":
                out[i] = (0.1 * r, 0.0, 0.0, 0.0, 0.0)
            elif m.direction == "x":
                out[i] = (0.0, r, 0.0, -py * r, 0.0)
            else:
                out[i] = (0.0, 0.0, r, px * r, 0.0)
    return out


def accel_ground_projection(s: Scenario) -> np.ndarray:
    """(n_accel, 3) projection of the ground acceleration [z, x, y] on each accelerometer axis."""
    mounts = _mounts(s)
    out = np.zeros((len(mounts), 3))
    for i, m in enumerate(mounts):
        out[i, {"z": 0, "x": 1, "y": 2}[m.direction]] = 1.0
    return out


def sensor_table(scenario: Scenario) -> list[SensorSpec]:
    """The layout's accelerometers (four per NI-9234 module), its load cells (LC1..LC4, none in
    the spectrum set-up) and, when the bin has a weighed tray, TRAY, in that order."""
    s = scenario
    ins = s.instruments
    corners = (ins.accel_sensor_highpass_hz, ins.daq_highpass_hz)
    out: list[SensorSpec] = []
    for i, m in enumerate(_mounts(s)):
        module = i // 4 + 1
        pos = tuple(round(v, 4) for v in _position(m, s))
        out.append(
            SensorSpec(
                channel_id=m.serial,
                source="ni",
                quantity="accel",
                unit="m/s^2",
                device_id=f"NI-9234-M{module}",
                sensor_model=ins.accel_model,
                sensor_serial=m.serial,
                location=m.location,
                position_m=pos,
                direction=m.direction,
                sensitivity=ins.accel_sensitivity_v_per_m_s2,
                sensitivity_unit="V/(m/s^2)",
                range_min=-ins.accel_range_m_s2,
                range_max=ins.accel_range_m_s2,
                daq_module=f"NI-9234-M{module}",
                daq_slot=module,
                daq_channel=i % 4,
                highpass_corners_hz=corners,
                noise_rms=ins.accel_noise_rms_m_s2,
                beside_load_cell=m.beside,
            )
        )
    rated_n = ins.lc_rated_kg * G
    lcs = load_cell_ids(s)
    for j, (lc, p) in enumerate(zip(lcs, load_cell_positions(s)[: len(lcs)], strict=True)):
        out.append(
            SensorSpec(
                channel_id=lc,
                source="hbm",
                quantity="force",
                unit="N",
                device_id="MX840A-1",
                sensor_model=ins.lc_model,
                sensor_serial=f"{lc}-{ins.lc_model.split('/')[-1]}",
                location="leg",
                position_m=tuple(round(float(v), 4) for v in p),
                direction="z",
                sensitivity=ins.lc_rated_output_mv_v / rated_n,
                sensitivity_unit="(mV/V)/N",
                range_min=-rated_n,
                range_max=rated_n,
                daq_module="MX840A-1",
                daq_slot=1,
                daq_channel=j,
                highpass_corners_hz=(),
                noise_rms=ins.lc_noise_fraction * rated_n,
                beside_load_cell=None,
            )
        )
    if s.bin.has_tray:
        z_tray = -s.bin.fall_height_m
        # 4.4: the AGX-1 beams on AWE's AJIK6 logger; 4.5: on the second QuantumX
        tray_daq = "AJIK6" if s.layout == "spectrum" else "MX840A-2"
        out.append(
            SensorSpec(
                channel_id="TRAY",
                source="hbm",
                quantity="tray_mass",
                unit="kg",
                device_id=tray_daq,
                sensor_model=ins.tray_model,
                sensor_serial="TRAY-AGX1x4",
                location="tray",
                position_m=(0.0, 0.0, round(z_tray, 4)),
                direction="z",
                sensitivity=0.0,
                sensitivity_unit="n/a",
                range_min=0.0,
                range_max=ins.tray_capacity_kg,
                daq_module=tray_daq,
                daq_slot=2,
                daq_channel=0,
                highpass_corners_hz=(),
                noise_rms=ins.tray_noise_kg,
                beside_load_cell=None,
            )
        )
    return out
