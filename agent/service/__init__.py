"""The agent process around :mod:`agent.monitor`: Zenoh in and out, restart take-over, records.

``siloquake agent``, ``siloquake demo`` and ``siloquake status`` live here.
"""
