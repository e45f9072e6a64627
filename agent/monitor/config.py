"""The agent's TOML configuration: the bin, the channel map and the alert thresholds.

Every field has a default suited to the 1:10 model bin (thesis Table 6-2), so the agent runs with
no file at all; ``docs/agent-config.toml`` is a complete, commented example. A bad file is refused
with a :class:`ConfigError` naming the field (``alerts.quake_level.raise``), never half-applied.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from agent.monitor.alerts import RuleConfig, Severity
from agent.monitor.mass import MassConfig
from drivers import wire
from drivers.errors import SiloquakeError
from drivers.layout import LOAD_CELL_IDS

MAX_HHT_WINDOW_S = 600.0
MAX_HHT_CHANNELS = 256
MAX_QUAKE_BAND_HZ = 50.0
# Mounting places of accelerometers as the drivers' channel metadata names them (ChannelInfo
# .location; drivers/layout.py: "hopper" on the bin, "frame" on the support frame; a plant may
# also have sensors on the "foundation").
ACCEL_LOCATIONS = ("hopper", "frame", "foundation")
# DIN 4150-3 judges vibration of structures and their foundations, not the shell of a bin.
DIN4150_DEFAULT_LOCATIONS = ("frame", "foundation")


class ConfigError(SiloquakeError, ValueError):
    """A configuration value that is missing, mistyped or out of range; names the field."""


@dataclass(frozen=True)
class BinConfig:
    """Structure of the bin for the equation of silo quaking (thesis 6.2, Eq 6-3 to 6-7)."""

    id: str = "tlo1"
    stationary_mass_kg: float = 175.0  # Table 6-2
    stiffness_n_per_m: float = 4.55e6  # Table 6-2, vertical, at the supports
    damping_ratio: float = 0.02  # Table 6-2
    capacity_kg: float = 2500.0  # ore the bin holds when full
    tare_from_data: bool = False  # calibrate the tare from an empty-bin period instead
    lateral_stiffness_ratio: float = 0.1  # lateral / vertical stiffness (DOMAIN: about 1/10)
    # The resonance rule judges a mode while the pulse harmonic nearest it amplifies at least
    # this much (agent.monitor.resonance: D(r); 5 at 2 %: |r - 1| within about 10 %).
    resonance_min_amplification: float = 5.0
    # The flow scale and instruments: the mass estimator's settings follow from these
    # (agent.monitor.mass.MassConfig.for_bin, docs/estimator.md "Settings from the bin").
    rated_outflow_kg_s: float = 80.0  # gate fully open (model: 2 t in 25 s at 400 mm)
    feed_rate_kg_s: float = 0.0  # nominal conveyor feed onto the bin, 0: no feed
    has_tray: bool = True  # discharged ore lands on weighed tray beams (model bin, App. A)
    load_cell_rated_kg: float = 5000.0  # rated capacity of each of the 4 load cells (RSCC3/5T)
    # The stream's exit speed v_out = W / (rho_b A_out): jet thrust W v_out on the load cells
    # (thesis 6.2, Sommerfeld term), impact W (t_f + v_out / g) on the tray (docs/estimator.md)
    bulk_density_kg_m3: float = 2480.0  # ore at 0-2 % moisture (thesis ch. 7; DEM used 2334)
    outlet_diameter_m: float = 0.4  # model bin: 0.2-0.4 m openings; full scale 1.5 m
    fall_height_m: float = 0.6  # outlet to the tray (or wagon) surface
    # Gate openings and closings (issue 15 item 2): when the live flow state starts or ends a
    # discharge (0.5-1.3 s after the gate moves on the model bin), the quake alarm needs
    # 1 + (opening_level_factor - 1) exp(-t / opening_decay_s) times its raise level, and the
    # warning the same lift in m/s^2 (agent.monitor.pipeline): the opening surge and the
    # gate's jolt ring the sway down over about 1 / (zeta omega) (2.9 s at 2.7 Hz and 2 %),
    # while a lock-in that starts at the opening grows through it. A choice from the
    # simulator (docs/agent.md); factor 1: no special treatment.
    opening_level_factor: float = 2.5
    opening_decay_s: float = 3.0


@dataclass(frozen=True)
class ChannelConfig:
    """Which channel does what. Empty means: take it from the drivers' channel metadata."""

    eom: dict[str, str] = field(default_factory=dict)  # load cell -> accelerometer beside it
    structure: dict[str, float] = field(default_factory=dict)  # accelerometer -> vote weight
    ignore: tuple[str, ...] = ()
    # The accelerometers the din4150 rule judges: these ids when given, else every accelerometer
    # whose metadata location is one of ``din4150_locations``.
    din4150: tuple[str, ...] = ()
    din4150_locations: tuple[str, ...] = DIN4150_DEFAULT_LOCATIONS

    def applies_din4150(self, info: wire.ChannelInfo) -> bool:
        """Whether the din4150 rule judges this accelerometer (by id, else by location)."""
        if self.din4150:
            return info.channel_id in self.din4150
        return info.location in self.din4150_locations

    @staticmethod
    def din4150_part(info: wire.ChannelInfo) -> str:
        """The part of DIN 4150-3 Table 1 (line 1) that judges this accelerometer
        (``agent.monitor.levels.DIN4150_PARTS``): the foundation's frequency-dependent values
        for a sensor on a foundation, or one with no direction in its metadata (the lowest
        values below 10 Hz); above the foundation the structure's own values, the highest
        floor's horizontal value for a horizontal sensor and the floors' vertical one for a
        vertical sensor (docs/agent.md, rule din4150)."""
        if info.location == "foundation" or info.direction not in ("x", "y", "z"):
            return "foundation"
        return "structure_vertical" if info.direction == "z" else "structure_horizontal"


@dataclass(frozen=True)
class ModesConfig:
    """Bands about the global modes in the quake level rules (agent.monitor.modes; issue 15
    item 1). A channel's quake level is the larger of its quake-band RMS and, for each mode
    band it is judged in (vertical channels: the vertical mode; horizontal ones: torsion), the
    band's level scaled so that ``<mode>_raise_m_s2`` counts as the alarm's raise level and
    ``warning_fraction`` of it as the warning's. Levels chosen from ordinary 200-400 mm
    discharges of the simulator on seeds 300-305 and 65 warm gate openings on 310-312 (no test
    or bench seed): the highest third-channel band level (after the opening scale) was 0.12-
    0.17 m/s^2 vertical (the jolt as the last ore leaves) and 0.14 m/s^2 in the torsion band
    (the sway late in a 400 mm discharge), up to 0.4 m/s^2 of real torsion where an ordinary
    pulse rate passes the torsion mode late in a discharge (docs/agent.md). The warning sits at
    half the alarm in the quake band and in the bands (``warning_fraction``): the alarm follows
    it by ``alerts.quake_level.stage_s``, so an earlier warning is a quicker alarm; at 0.5 no
    warning was added on ordinary discharges of seeds 300-305 and 520-522 or 150 warm
    openings of seeds 610-615 against 0.75 (0.4 added five)."""

    enabled: bool = True
    # band f / ratio .. ratio f about each mode: vertical lock-ins detuned by up to 20 %; the
    # torsion band narrower, so the sway at f_rz / 1.4 in the same channels stays out of it
    vertical_band_ratio: float = 1.25
    torsion_band_ratio: float = 1.15
    # f_rz / f_lateral: the simulator's choice (drivers.scenarios.Structure; the thesis names
    # the torsional mode, Figure 6-1, without a frequency); a plant's bin needs its own.
    torsion_freq_ratio: float = 1.4
    # below the vertical band, the vertical mode forced by a partly locked pulse train: a band
    # centred on vertical_forced_centre x f_z, 0.44-0.81 f_z (lock strengths ~0.4-0.8), judged
    # at vertical_raise_m_s2
    vertical_forced_centre: float = 0.6
    vertical_forced_band_ratio: float = 1.35
    vertical_raise_m_s2: float = 0.4
    torsion_raise_m_s2: float = 0.6
    warning_fraction: float = 0.5
    # A vertical channel also counts as at the alarm's raise level when its vertical bands are
    # at vertical_relative_ratio x their median of 2-10 s before (agent.monitor.baseline) AND
    # at vertical_relative_min_m_s2, in a discharge the flow state saw start (0: off). Chosen
    # on ordinary discharges of seeds 300-303, 501 and 520-522: once judged, the third-channel
    # level reached 0.099 m/s^2 (a 0.4 s burst late in a 400 mm run), 0.071 elsewhere, and
    # its ratio 3.6 below that (docs/agent.md).
    vertical_relative_ratio: float = 3.0
    vertical_relative_min_m_s2: float = 0.15


@dataclass(frozen=True)
class HhtConfig:
    window_s: float = 10.0
    hop_s: float = 1.0
    quake_band_hz: float = 3.0
    max_channels: int = 16


# Levels are in the units of the value each rule watches (see docs/agent.md).
# fmt: off
DEFAULT_RULES: tuple[RuleConfig, ...] = (
    RuleConfig("quake_level", raise_level=0.6, clear_level=0.3, severity=Severity.ALARM,
               clear_duration_s=3.0, vote=3.0,
               stage_after="quake_level_warning", stage_s=0.3,
               description="quake-band (< 3 Hz) acceleration RMS on the structure, or the "
                           "level about a global mode scaled to it ([modes]), m/s^2; staged after "
                           "its warning (stage_s)"),
    RuleConfig("quake_level_warning", raise_level=0.3, clear_level=0.25,
               clear_duration_s=3.0, vote=3.0,
               description="quake-band acceleration RMS on the structure ringing up towards "
                           "the alarm level (the alarm's first stage), m/s^2"),
    RuleConfig("resonance", raise_level=0.2, clear_level=0.1, min_duration_s=0.5,
               clear_duration_s=3.0,
               description="lock-in: share of the excitation's power within +-2 zeta f_n of a "
                           "natural frequency (vertical, lateral) that a pulse harmonic sits "
                           "at"),
    RuleConfig("stiffness_loss", raise_level=0.85, clear_level=0.92, severity=Severity.ALARM,
               min_duration_s=2.0, clear_duration_s=5.0, above=False,
               description="identified support stiffness as a fraction of the configured "
                           "stiffness"),
    RuleConfig("support_residual", raise_level=0.25, clear_level=0.15, min_duration_s=2.0,
               clear_duration_s=5.0,
               description="support residual RMS as a fraction of the dynamic reaction RMS"),
    RuleConfig("din4150", raise_level=1.0, clear_level=0.8, clear_duration_s=5.0,
               description="peak velocity as a fraction of the DIN 4150-3 line 1 guideline value"),
    RuleConfig("sensor_health", raise_level=0.5, clear_level=0.5, severity=Severity.ADVISORY,
               clear_duration_s=2.0,
               description="channels in a bad data-quality state (flat, NaN, saturated, silent)"),
    RuleConfig("bin_config", raise_level=0.05, clear_level=0.02, severity=Severity.ADVISORY,
               min_duration_s=5.0, clear_duration_s=5.0,
               description="load cells weigh outside [bin.stationary_mass_kg, "
                           "bin.stationary_mass_kg + bin.capacity_kg]: excess as a fraction of "
                           "bin.capacity_kg (the configuration does not describe this bin)"),
    RuleConfig("bin_description", raise_level=1.0, clear_level=1.0, severity=Severity.ADVISORY,
               description="the [bin] of the configuration differs from the bin the drivers "
                           "describe (RunInfo.bin): per field, relative difference over its "
                           "tolerance (5 %; rated outflow 25 %, feed 10 %)"),
    RuleConfig("mass_degraded", raise_level=0.5, clear_level=0.5, clear_duration_s=2.0,
               description="mass from a sum reconstructed without a bad load cell (1) or "
                           "unavailable (2)"),
)
# fmt: on


@dataclass(frozen=True)
class AgentConfig:
    bin: BinConfig = field(default_factory=BinConfig)
    channels: ChannelConfig = field(default_factory=ChannelConfig)
    hht: HhtConfig = field(default_factory=HhtConfig)
    modes: ModesConfig = field(default_factory=ModesConfig)
    rules: tuple[RuleConfig, ...] = DEFAULT_RULES

    def rule(self, name: str) -> RuleConfig:
        return next(r for r in self.rules if r.name == name)


_RULE_KEYS = {
    "raise": "raise_level",
    "clear": "clear_level",
    "severity": "severity",
    "min_duration_s": "min_duration_s",
    "clear_duration_s": "clear_duration_s",
    "vote": "vote",
    "weights": "weights",
    "stage_s": "stage_s",
}


def load_config(path: str | Path | None = None, text: str | None = None) -> AgentConfig:
    """Read a TOML config (file or text); missing sections and fields keep their defaults."""
    if path is None and text is None:
        return AgentConfig()
    try:
        raw = tomllib.loads(text) if text is not None else tomllib.loads(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config is not valid TOML: {exc}") from None
    return parse_config(raw)


def parse_config(raw: dict[str, Any]) -> AgentConfig:
    _only(raw, {"bin", "channels", "hht", "modes", "alerts"}, "")
    cfg = AgentConfig(
        bin=_dataclass(BinConfig, raw.get("bin", {}), "bin"),
        channels=_channels(raw.get("channels", {})),
        hht=_dataclass(HhtConfig, raw.get("hht", {}), "hht"),
        modes=_dataclass(ModesConfig, raw.get("modes", {}), "modes"),
        rules=_rules(raw.get("alerts", {})),
    )
    check_bin(cfg.bin)
    m = cfg.modes
    for name in ("vertical_band_ratio", "torsion_band_ratio", "vertical_forced_band_ratio"):
        if not 1.05 <= getattr(m, name) <= 2.0:
            raise ConfigError(f"modes.{name} must be in [1.05, 2], got {getattr(m, name)}")
    for name in ("torsion_freq_ratio", "vertical_raise_m_s2", "torsion_raise_m_s2",
                 "vertical_relative_min_m_s2"):  # fmt: skip
        if not getattr(m, name) > 0:
            raise ConfigError(f"modes.{name} must be positive, got {getattr(m, name)}")
    if not (m.vertical_relative_ratio == 0 or m.vertical_relative_ratio > 1):
        raise ConfigError(
            f"modes.vertical_relative_ratio must be 0 (off) or above 1, got "
            f"{m.vertical_relative_ratio}"
        )
    if not 0 < m.vertical_forced_centre < 1:
        raise ConfigError(
            f"modes.vertical_forced_centre must be in (0, 1), got {m.vertical_forced_centre}"
        )
    if not 0 < m.warning_fraction <= 1:
        raise ConfigError(f"modes.warning_fraction must be in (0, 1], got {m.warning_fraction}")
    h = cfg.hht
    if not (h.window_s > 0 and 0 < h.hop_s <= h.window_s):
        raise ConfigError("hht.hop_s must be positive and at most hht.window_s")
    if not h.quake_band_hz > 0.1:
        raise ConfigError(f"hht.quake_band_hz must be above 0.1 Hz, got {h.quake_band_hz}")
    if not 0 <= h.max_channels <= MAX_HHT_CHANNELS:
        raise ConfigError(
            f"hht.max_channels must be in [0, {MAX_HHT_CHANNELS}], got {h.max_channels}"
        )
    # Bounds on sizes: the HHT buffers window_s of a 128 S/s copy per channel.
    if h.window_s > MAX_HHT_WINDOW_S:
        raise ConfigError(f"hht.window_s must be at most {MAX_HHT_WINDOW_S:g} s, got {h.window_s}")
    if h.quake_band_hz > MAX_QUAKE_BAND_HZ:
        raise ConfigError(
            f"hht.quake_band_hz must be at most {MAX_QUAKE_BAND_HZ:g} Hz (the HHT copy is "
            f"sampled at 128 S/s), got {h.quake_band_hz}"
        )
    return cfg


def check_bin(b: BinConfig, where: str = "bin") -> BinConfig:
    """``b`` if it describes a bin the agent can monitor, else ConfigError naming the field
    (``where.field``: ``bin`` for the config file, ``RunInfo.bin`` for the drivers')."""
    _id(f"{where}.id", b.id)
    for name in ("stationary_mass_kg", "stiffness_n_per_m", "capacity_kg", "rated_outflow_kg_s",
                 "load_cell_rated_kg", "bulk_density_kg_m3", "outlet_diameter_m",
                 "fall_height_m"):  # fmt: skip
        if not getattr(b, name) > 0:
            raise ConfigError(f"{where}.{name} must be positive, got {getattr(b, name)}")
    if not 0 < b.lateral_stiffness_ratio <= 10:
        raise ConfigError(f"{where}.lateral_stiffness_ratio must be in (0, 10], got "
                          f"{b.lateral_stiffness_ratio}")  # fmt: skip
    if not b.resonance_min_amplification >= 1:
        raise ConfigError(f"{where}.resonance_min_amplification must be >= 1, got "
                          f"{b.resonance_min_amplification}")  # fmt: skip
    if not 0 < b.opening_decay_s <= 60:
        raise ConfigError(f"{where}.opening_decay_s must be in (0, 60], got {b.opening_decay_s}")
    if not 1 <= b.opening_level_factor <= 10:
        raise ConfigError(f"{where}.opening_level_factor must be in [1, 10], got "
                          f"{b.opening_level_factor}")  # fmt: skip
    if not b.feed_rate_kg_s >= 0:
        raise ConfigError(f"{where}.feed_rate_kg_s must not be negative, got {b.feed_rate_kg_s}")
    if 4 * 1.5 * b.load_cell_rated_kg < b.stationary_mass_kg + b.capacity_kg:
        # a full bin beyond the cells' safe overload (150 % of rated) cannot be weighed
        raise ConfigError(
            f"{where}.capacity_kg + {where}.stationary_mass_kg "
            f"({b.capacity_kg + b.stationary_mass_kg:g} kg) exceed the safe load of the four "
            "load cells (4 x 1.5 x "
            f"{where}.load_cell_rated_kg = {6 * b.load_cell_rated_kg:g} kg)"
        )
    if not 0 <= b.damping_ratio < 1:
        raise ConfigError(f"{where}.damping_ratio must be in [0, 1), got {b.damping_ratio}")
    return b


# The [bin] fields a drivers' BinDescription carries (wire.BinDescription, less its label).
DESCRIBED_BIN_FIELDS = tuple(f.name for f in fields(wire.BinDescription) if f.name != "label")


# What a drivers' description may claim (SI): generous for any bin on earth, but bounded, as
# everything from the network: the estimator's time constants and buffers scale with them.
DESCRIBED_BIN_BOUNDS = {
    "capacity_kg": (1.0, 1e8), "stationary_mass_kg": (0.0, 1e8),
    "stiffness_n_per_m": (0.0, 1e13), "rated_outflow_kg_s": (0.0, 1e5),
    "feed_rate_kg_s": (0.0, 1e5), "load_cell_rated_kg": (0.0, 1e8),
    "bulk_density_kg_m3": (100.0, 1e4), "outlet_diameter_m": (0.0, 20.0),
    "fall_height_m": (0.0, 100.0),
}  # fmt: skip


def bin_from_description(desc: wire.BinDescription, bin_id: str) -> BinConfig:
    """The ``[bin]`` the drivers describe (``RunInfo.bin``), checked as a config section would
    be and within ``DESCRIBED_BIN_BOUNDS``: from the network, so a ConfigError names the
    offending ``RunInfo.bin`` field."""
    values = {}
    for name in DESCRIBED_BIN_FIELDS:
        default = getattr(BinConfig(), name)
        values[name] = _typed(getattr(desc, name), type(default), f"RunInfo.bin.{name}")
        lo, hi = DESCRIBED_BIN_BOUNDS.get(name, (-math.inf, math.inf))
        if not lo <= values[name] <= hi:
            raise ConfigError(f"RunInfo.bin.{name} must be in [{lo:g}, {hi:g}], got "
                              f"{values[name]!r}")  # fmt: skip
    return check_bin(BinConfig(id=bin_id, **values), "RunInfo.bin")


# Relative difference tolerated between a configured and a described field (else 5 %): the
# rated outflow is an operating figure (Beverloo's law is good to ~20 %), the feed a setting.
BIN_FIELD_TOLERANCE = {"rated_outflow_kg_s": 0.25, "feed_rate_kg_s": 0.1}


def bin_differences(configured: BinConfig, described: BinConfig) -> dict[str, float]:
    """Per field ``bin.<name>``: the relative difference (to the larger value) between the
    configured bin and the one the drivers describe, over its tolerance
    (``BIN_FIELD_TOLERANCE``, else 0.05); 2 for a flag such as ``has_tray`` that differs. Above
    1 they disagree (the values of rule ``bin_description``)."""
    out = {}
    for name in DESCRIBED_BIN_FIELDS:
        a, b = getattr(configured, name), getattr(described, name)
        if isinstance(a, bool):
            d = 0.0 if a == b else 1.0
        else:
            d = abs(a - b) / max(abs(a), abs(b)) if max(abs(a), abs(b)) > 0 else 0.0
        tol = 0.5 if isinstance(a, bool) else BIN_FIELD_TOLERANCE.get(name, 0.05)
        out[f"bin.{name}"] = d / tol
    return out


def _id(where: str, value: str) -> str:
    """The key-segment rule of the wire contract, as for ``--bin-id`` on the command line."""
    try:
        return wire.check_name(where, value)
    except wire.WireError as exc:
        raise ConfigError(str(exc)) from None


def mass_config(b: BinConfig) -> MassConfig:
    """The mass estimator's settings for the bin described by ``b`` (MassConfig.for_bin)."""
    return MassConfig.for_bin(
        b.capacity_kg,
        None if b.tare_from_data else b.stationary_mass_kg,
        rated_outflow_kg_s=b.rated_outflow_kg_s,
        expect_tray=b.has_tray,
        has_feed=b.feed_rate_kg_s > 0,
        bulk_density_kg_m3=b.bulk_density_kg_m3,
        outlet_diameter_m=b.outlet_diameter_m,
        fall_height_m=b.fall_height_m,
    )


# Fields an older configuration may still hold, and what took their place.
RETIRED = {
    "resonance_min_m_s2": "the resonance rule judges the excitation's pulse rate now; a mode "
    "is judged while its dynamic amplification is at least bin.resonance_min_amplification "
    "(docs/agent.md, rule resonance)",
}


def _only(table: Any, allowed: set[str], where: str) -> None:
    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'config'} must be a table")
    unknown = set(table) - allowed
    if unknown:
        prefix = f"{where}." if where else ""
        name = sorted(unknown)[0]
        if name in RETIRED:
            raise ConfigError(f"config field {prefix}{name} is retired: {RETIRED[name]}")
        raise ConfigError(
            f"unknown config field {prefix}{name} (known: {', '.join(sorted(allowed))})"
        )


def _dataclass(cls, table: Any, where: str):
    names = {f.name: f for f in fields(cls)}
    _only(table, set(names), where)
    values = {}
    for key, value in table.items():
        default = getattr(cls(), key)
        values[key] = _typed(value, type(default), f"{where}.{key}")
    return cls(**values)


def _typed(value: Any, kind: type, where: str) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is int and not (isinstance(value, int) and not isinstance(value, bool)):
        raise ConfigError(f"{where} must be a whole number, got {value!r}")
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where} must be finite, got {value!r}")
        return kind(value)
    if kind is str:
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{where} must be a non-empty string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported value {value!r}")


def _channels(table: Any) -> ChannelConfig:
    _only(table, {"eom", "structure", "ignore", "din4150", "din4150_locations"}, "channels")
    eom = table.get("eom", {})
    _only(eom, set(LOAD_CELL_IDS), "channels.eom")
    eom = {k: _id(f"channels.eom.{k}", _typed(v, str, f"channels.eom.{k}")) for k, v in eom.items()}
    structure = table.get("structure", {})
    if not isinstance(structure, dict):
        raise ConfigError("channels.structure must be a table of accelerometer = weight")
    structure = {
        _id("channels.structure key", k): _typed(v, float, f"channels.structure.{k}")
        for k, v in structure.items()
    }
    for k, w in structure.items():
        if w < 0:
            raise ConfigError(f"channels.structure.{k} must not be negative, got {w}")
    ignore = table.get("ignore", [])
    if not isinstance(ignore, list):
        raise ConfigError("channels.ignore must be a list of channel ids")
    ignore = tuple(_id("channels.ignore[]", _typed(v, str, "channels.ignore[]")) for v in ignore)
    din = table.get("din4150", [])
    if not isinstance(din, list):
        raise ConfigError("channels.din4150 must be a list of accelerometer ids")
    din = tuple(_id("channels.din4150[]", _typed(v, str, "channels.din4150[]")) for v in din)
    for cid in din:
        if cid in ignore:
            raise ConfigError(f"channels.din4150 names {cid}, which channels.ignore excludes")
    locations = table.get("din4150_locations", list(DIN4150_DEFAULT_LOCATIONS))
    if not isinstance(locations, list):
        raise ConfigError(
            "channels.din4150_locations must be a list of mounting places "
            f"({', '.join(ACCEL_LOCATIONS)})"
        )
    for v in locations:
        if v not in ACCEL_LOCATIONS:
            raise ConfigError(
                f"channels.din4150_locations: unknown mounting place {v!r} (known: "
                f"{', '.join(ACCEL_LOCATIONS)})"
            )
    if not din and not locations:
        raise ConfigError(
            "channels.din4150 and channels.din4150_locations are both empty: the din4150 rule "
            "would judge no sensor; name the frame or foundation accelerometers, or keep the "
            "default locations"
        )
    return ChannelConfig(
        eom=eom,
        structure=structure,
        ignore=ignore,
        din4150=din,
        din4150_locations=tuple(locations),
    )


def _rules(table: Any) -> tuple[RuleConfig, ...]:
    defaults = {r.name: r for r in DEFAULT_RULES}
    _only(table, set(defaults), "alerts")
    out = []
    for name, rule in defaults.items():
        overrides = table.get(name, {})
        where = f"alerts.{name}"
        _only(overrides, set(_RULE_KEYS), where)
        values = {}
        for key, value in overrides.items():
            target = _RULE_KEYS[key]
            if key == "severity":
                try:
                    values[target] = Severity.parse(value)
                except ValueError as exc:
                    raise ConfigError(f"{where}.severity: {exc}") from None
            elif key == "weights":
                if not isinstance(value, dict):
                    raise ConfigError(f"{where}.weights must be a table of channel = weight")
                values[target] = {
                    k: _typed(v, float, f"{where}.weights.{k}") for k, v in value.items()
                }
            else:
                values[target] = _typed(value, float, f"{where}.{key}")
        try:
            out.append(replace(rule, **values))
        except ValueError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return tuple(out)
