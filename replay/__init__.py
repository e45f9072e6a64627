"""Record and replay: Zenoh streams to crash-safe MCAP files and back (see docs/recording.md).

``mcap_writer`` (chunked, flushed writer), ``mcap_reader`` (reads complete, truncated and damaged
files), ``recorder`` (Zenoh or simulator -> MCAP), ``player`` (MCAP -> Zenoh with original
timing), ``repair``, ``info``, and the ``siloquake record/replay/info/repair`` subcommands.
"""
