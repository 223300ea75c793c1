"""Regenerate the bundled virtual PMMA dataset: `python -m vsjax.data.make_default [OUT]`.

A virtual sample modelled on the paper (three plates 1.55, 1.98, 3.15 mm; PMMA
dispersion through n = 1.495 at 560 nm; Gamma 2.4; mu, kappa, g spectra with the paper's qualitative trends,
`vsjax._synth.pmma_like_truth`; a slightly rough Beckmann relief on both faces;
430-700 nm), measured by the default virtual goniometer with the paper's noise
(7 percent per value, scale factors within 3 percent).  Every setting is
recorded in the file.  The walks are deterministic for a seed on one machine;
across machines and XLA versions float32 rounding may differ, so a rerun
reproduces the shipped file to the MC standard error, bit for bit only on the
same software and hardware (`tests/test_bundled.py` checks a slice).
"""

import sys
import time

import numpy as np

from .._dataset import write_netcdf
from .._dispersion import pmma
from .._interface import Rough
from .._relief import Beckmann
from .._synth import PAPER_PLATES, Noise, pmma_like_truth, synthesize
from . import default_dataset_path

WAVELENGTHS = np.arange(430.0, 701.0, 10.0)
RELIEF_ALPHA = 0.05
SETTINGS = dict(photons=20_000, steps=4000, seed=2024, precision="float32")
NOISE = Noise(rel=0.07, scale_max=0.03, smoothing=1, seed=560)


def host_index(wavelength_nm: float) -> float:
    """PMMA dispersion shifted to the paper's n = 1.495 at 560 nm."""
    return float(pmma(wavelength_nm) - pmma(560.0) + 1.495)


def make(wavelengths=WAVELENGTHS, progress=None):
    face = Rough(Beckmann(RELIEF_ALPHA))
    return synthesize(
        pmma_like_truth(), wavelengths, PAPER_PLATES, n=host_index, front=face, back=face,
        noise=NOISE, provenance="virtual milky PMMA (vsjax.data.make_default); not a measurement",
        progress=progress, **SETTINGS,
    )


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    out = argv[0] if argv else default_dataset_path()
    t0 = time.perf_counter()
    ds = make(progress=lambda m: print(f"{time.perf_counter() - t0:7.1f} s  {m}", file=sys.stderr, flush=True))
    write_netcdf(ds, out)
    print(f"wrote {out} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
