"""Named speed/accuracy settings shared by the commands.

The standard errors quoted are for R of the paper's thinnest PMMA plate
(h/mu = 10, albedo 0.999, g = 0.75, n = 1.495, normal incidence): the per-photon
standard deviation there is 0.46, so stderr = 0.46 / sqrt(photons).  Step caps
keep the residual below 1e-3 up to h/mu = 40 (`benchmarks/forward.py`).
`auto` (`vsjax forward` only) measures instead of guessing: photons for a
relative standard error of `--target` on R and T (`_estimate.photons_for`), and
steps in chunks until the residual is a tenth of the MC error.
"""

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    photons: int | str
    steps: int | str
    note: str


PRESETS = {
    "quick": Preset(20_000, 2_000, "stderr ~3e-3 on R; for trying things out"),
    "standard": Preset(200_000, 4_000, "stderr ~1e-3 on R"),
    "precise": Preset(2_000_000, 8_000, "stderr ~3e-4 on R"),
    "auto": Preset("auto", "auto", "relative stderr --target on R and T, no truncation bias"),
}
