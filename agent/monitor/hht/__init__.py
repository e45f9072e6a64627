"""Hilbert-Huang transform (thesis 3.6): EMD, EEMD, CEEMDAN and the Hilbert spectrum.

* :func:`emd` - empirical mode decomposition, (n_imfs + 1, n) with the residue last.
* :func:`eemd` - ensemble EMD (Wu & Huang 2009).
* :func:`ceemdan` - improved CEEMDAN (Colominas, Schlotthauer & Torres 2014);
  :func:`ceemdan_modes` yields its modes one at a time.
* :func:`instantaneous` - instantaneous amplitude and frequency (normalised Hilbert transform).
* :func:`hilbert_spectrum` - H(f, t) on a frequency grid; see also
  :func:`agent.monitor.spectra.marginal_spectrum`.
"""

from agent.monitor.hht.emd import EMDInfo, HHTInputError, Sifting, emd
from agent.monitor.hht.ensemble import ceemdan, ceemdan_modes, eemd, noise_length
from agent.monitor.hht.hilbert import (
    HilbertSpectrum,
    hilbert_spectrum,
    instantaneous,
    normalize_imf,
)

__all__ = [
    "EMDInfo",
    "HHTInputError",
    "HilbertSpectrum",
    "Sifting",
    "ceemdan",
    "ceemdan_modes",
    "eemd",
    "emd",
    "hilbert_spectrum",
    "instantaneous",
    "noise_length",
    "normalize_imf",
]
