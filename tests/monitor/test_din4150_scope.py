"""DIN 4150-3 judges the structure, not the bin's shell: which accelerometers the rule uses."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.monitor.config import AgentConfig, ChannelConfig, ConfigError, load_config
from agent.monitor.levels import din4150_3_limit_m_s
from agent.monitor.pipeline import BinPipeline
from drivers.sim_drivers import SimulatedDrivers

START_NS = 1_760_000_000_000_000_000
FREQ_HZ = 8.0  # above the quake band (3 Hz): only din4150 can answer it


def _run(config: AgentConfig, shaken: str, ppv_ratio: float, seed: int = 5) -> list:
    """A quiet bin with a steady FREQ_HZ vibration added from 4 s on to every accelerometer
    mounted at ``shaken``, at ``ppv_ratio`` times the DIN 4150-3 line 1 value; the raised
    din4150 alerts."""
    drivers = SimulatedDrivers("quiet", seed=seed, start_ns=START_NS)
    infos = drivers.channel_infos()
    where = {i.channel_id: i.location for i in infos if i.quantity == "accel"}
    pipe = BinPipeline(config, infos, start_ns=START_NS, hht=False)
    v_m_s = ppv_ratio * float(din4150_3_limit_m_s(FREQ_HZ))
    amp_m_s2 = 2 * math.pi * FREQ_HZ * v_m_s  # velocity amplitude v of a sine: a = 2 pi f v
    raised = []
    for batch in drivers.blocks(12.0):
        for block in batch:
            if where.get(block.channel_id) == shaken:
                n = len(block.samples)
                t = (block.t0_ns - START_NS) / 1e9 + np.arange(n) / block.sample_rate_hz
                block.samples = block.samples + np.where(
                    t >= 4.0, amp_m_s2 * np.sin(2 * math.pi * FREQ_HZ * t), 0.0
                )
            raised += [e for e in pipe.ingest(block).alerts if e.kind == "raised"]
    return [e for e in raised if e.rule == "din4150"], where


def test_hopper_vibration_does_not_raise_din4150_frame_vibration_does():
    cfg = AgentConfig()
    hopper, where = _run(cfg, "hopper", 2.0)
    assert hopper == []
    frame, _ = _run(cfg, "frame", 2.0)
    assert len(frame) == 1
    assert frame[0].channels and {where[c] for c in frame[0].channels} == {"frame"}
    # Below the guideline value the frame raises nothing.
    assert _run(cfg, "frame", 0.5)[0] == []


def test_the_configured_locations_or_ids_are_what_the_rule_judges():
    # The same hopper vibration raises once the hopper is named: the scope, not the signal,
    # kept it quiet above.
    cfg = AgentConfig(channels=ChannelConfig(din4150_locations=("hopper",)))
    raised, where = _run(cfg, "hopper", 2.0)
    assert len(raised) == 1 and {where[c] for c in raised[0].channels} == {"hopper"}
    # Explicit ids win over locations: one frame accelerometer only.
    cfg = load_config(text='[channels]\ndin4150 = ["SN44345"]\n')
    raised, _ = _run(cfg, "frame", 2.0)
    assert len(raised) == 1 and raised[0].channels == ("SN44345",)


@pytest.mark.parametrize(
    "text, message",
    [
        ('din4150_locations = ["shell"]', "unknown mounting place 'shell'"),
        ('din4150_locations = "frame"', "channels.din4150_locations must be a list"),
        ("din4150 = []\ndin4150_locations = []", "both empty"),
        ('din4150 = ["bad/id"]', "channels.din4150[]"),
        ('din4150 = "SN44345"', "channels.din4150 must be a list"),
        ('din4150 = ["SN44345"]\nignore = ["SN44345"]', "channels.ignore excludes"),
    ],
)
def test_din4150_scope_option_is_validated_with_a_clear_error(text, message):
    with pytest.raises(ConfigError) as err:
        load_config(text=f"[channels]\n{text}\n")
    assert message in str(err.value)
