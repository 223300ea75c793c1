"""What the plates buy: the posterior's width for candidate measurements.

`compare_designs(truth, designs, settings)` simulates, for each design (a set
of plate thicknesses and incidence angles), the integral R and T a sample
with parameters `truth` would give, without noise (the expected data), and
samples the posterior those data allow at the declared accuracy and scale
factor (`_sampling.sample_wavelength`, prior `Prior.around(truth)`).  The
widths of the 90 percent intervals then say how well each design pins each
parameter, before anyone cuts a sample.  Noise-free data put the posterior
where a typical noisy one would be, centred on the truth, so one run per
design suffices.

A design's thinnest plate brings its normal-incidence BTDF shape into the
likelihood where it is optically thin (`joint_shape`, as in `vsjax sample`):
Gamma moves that shape far more than R and T (the fit issue's numbers: 31
percent at h/mu = 2 against 1-2 percent).  Each theta ring of the shape counts
once at the declared accuracy, so what the shape tells grows with the rings
the goniometer has: `exits` (theta, phi) of its measured points, default a
coarse set, every 10 degrees in theta and three azimuths, which keeps the
synthesis cheap (`_synth.VIRTUAL_EXITS`: the virtual rig's 2.5 and 15 degrees).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ._instrument import Goniometer
from ._objective import build_scene
from ._posterior import NAMES, Prior, SampleSettings
from ._sampling import sample_wavelength

# exit directions (theta, phi) of the virtual measurement: a coarse set keeps
# the synthesis cheap
_COARSE = (np.arange(5.0, 90, 10.0), np.arange(30.0, 180, 60.0))


@dataclasses.dataclass(frozen=True)
class Design:
    """Plates {name: thickness mm} measured at `angles` (degrees in air)."""

    name: str
    plates: dict
    angles: tuple = (10.0, 20.0, 30.0, 45.0)
    joint_shape: bool | str = "auto"  # the thinnest plate's BTDF shape in the likelihood (`_sweep.shape_plate_for`)


def compare_designs(truth: dict, designs, settings: SampleSettings, *, n: float = 1.495, data_photons: int = 50_000,
                    wavelength_nm: float = 560.0, declared_rel_accuracy: float = 0.07, exits=None,
                    progress=None) -> list[dict]:
    """One row per design: the posterior median, 90 percent width and its ratio
    to the truth per parameter, the status, the wall time (module docstring)."""
    from ._sweep import shape_plate_for
    from ._synth import synthesize

    rows = []
    for d in designs:
        t0 = time.perf_counter()
        angles = tuple(float(a) for a in d.angles)
        theta, phi = _COARSE if exits is None else exits
        gon = Goniometer.from_points(theta, phi, incidence_deg=tuple(sorted({0.0, *angles})))
        ds = synthesize(truth, [wavelength_nm], d.plates, n=n, goniometer=gon, brdf_incidences=angles, btdf_incidences=(0.0,),
                        photons=data_photons, steps=settings.steps, seed=settings.seed + 101, precision=settings.precision,
                        declared_rel_accuracy=declared_rel_accuracy)
        scene = build_scene(ds, wavelength_nm, angles=angles, photons=settings.photons, steps=settings.steps,
                            seed=settings.seed, precision=settings.precision,
                            shape_plate=shape_plate_for(ds, wavelength_nm, truth["mu"], d.joint_shape))
        prior = Prior.around(truth["mu"], truth["kappa"], truth["g"])
        post, _, report = sample_wavelength(scene, prior, truth, settings, tag=d.name, check_modes=False)
        row = dict(design=d.name, plates=dict(d.plates), angles=list(angles), status=post.status,
                   shape_plate=None if scene.shape is None else scene.shape.plate,
                   emulator_rms=report["rms"], wall_s=time.perf_counter() - t0)
        for k in NAMES:
            s = post.summary[k]
            row[k] = dict(median=s["median"], width90=s["q95"] - s["q05"], relative_width90=(s["q95"] - s["q05"]) / abs(s["median"]),
                          verdict=s.get("verdict"))
        rows.append(row)
        if progress:
            progress(f"{d.name}: " + ", ".join(f"{k} {100 * row[k]['relative_width90']:.0f} %" for k in NAMES))
    return rows


def plot_designs(rows):
    """Relative 90 percent widths per parameter (bars) for each design."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 3.8), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / len(rows)
    x = np.arange(len(NAMES))
    for i, r in enumerate(rows):
        ax.bar(x + i * width, [100 * r[k]["relative_width90"] for k in NAMES], width, label=r["design"])
    ax.set_xticks(x + 0.4 - width / 2, NAMES)
    ax.set_ylabel("90 % interval / median (%)")
    ax.set_yscale("log")
    ax.legend(fontsize="x-small")
    ax.set_title("what the plates buy: posterior widths from expected (noise-free) data")
    return fig
