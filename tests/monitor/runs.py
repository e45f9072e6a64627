"""Runs of the pipeline on the simulator that several test modules share."""

from __future__ import annotations

from agent.monitor.config import AgentConfig
from agent.monitor.pipeline import BinPipeline
from drivers.scenarios import Scenario
from drivers.sim_drivers import SimulatedDrivers


def quake_level_raises(sc: Scenario, cfg: AgentConfig, seed: int) -> list[tuple[str, float]]:
    """(rule, time s) of every quake level alarm and warning raised on ``sc`` at ``seed``, fed
    block by block to a pipeline with ``cfg`` (HHT off)."""
    drivers = SimulatedDrivers(sc, seed=seed, start_ns=0)
    pipe = BinPipeline(cfg, drivers.channel_infos(), start_ns=0, hht=False)
    out = []
    for batch in drivers.blocks():
        for block in batch:
            out += [
                (e.rule, e.t_s)
                for e in pipe.ingest(block).alerts
                if e.kind == "raised" and e.rule.startswith("quake_level")
            ]
    return out
