"""One bin's processing, pure: decoded blocks in, estimates, spectra, data quality and alerts out.

Imports numpy, scipy, numba and ``drivers.wire`` types only: never zenoh, mcap or rerun
(``tests/test_layout.py`` checks it from the import graph), so everything here runs offline.
"""
