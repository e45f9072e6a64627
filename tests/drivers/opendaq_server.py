"""Test stand-in for a networked openDAQ device: the SDK's reference device served over native
streaming on ``PORT``. ``python -m tests.drivers.opendaq_server PORT [--rate HZ] [--amplitude V]
[--frequency HZ] [--channels N]``; prints ``ready`` once serving, runs until killed or stdin
closes. (openDAQ 3.40's server has no bind-address option: it listens on every interface, on a
random free port, for the seconds a test runs.)"""

from __future__ import annotations

import argparse
import sys


def serve(port: int, rate_hz: float, amplitude: float, frequency_hz: float, channels: int):
    import opendaq as daq

    b = daq.InstanceBuilder()
    b.set_root_device("daqref://device0")
    b.module_path = daq.OPENDAQ_MODULES_DIR
    b.global_log_level = daq.LogLevel.Error
    inst = b.build()
    inst.set_property_value("NumberOfChannels", channels)
    inst.set_property_value("GlobalSampleRate", float(rate_hz))
    for ch in inst.channels:
        ch.set_property_value("Amplitude", float(amplitude))
        ch.set_property_value("Frequency", float(frequency_hz))
        ch.set_property_value("NoiseAmplitude", 0.0)
    kind = daq.IComponentType.cast_from(inst.available_server_types["OpenDAQNativeStreaming"])
    cfg = kind.create_default_config()
    cfg.set_property_value("NativeStreamingPort", int(port))
    inst.add_server("OpenDAQNativeStreaming", cfg)
    return inst


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("port", type=int)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--amplitude", type=float, default=5.0)
    p.add_argument("--frequency", type=float, default=10.0)
    p.add_argument("--channels", type=int, default=2)
    a = p.parse_args()
    inst = serve(a.port, a.rate, a.amplitude, a.frequency, a.channels)  # noqa: F841 - kept alive
    print("ready", flush=True)
    sys.stdin.read()  # until the test closes our stdin (or kills us)


if __name__ == "__main__":
    main()
