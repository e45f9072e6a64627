"""Offline tools on recordings and CSVs: ``siloquake analyze`` and ``siloquake respond``."""
