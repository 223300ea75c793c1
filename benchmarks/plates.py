"""What the plates buy (issue 6, item 5): posterior widths for candidate designs.

    python benchmarks/plates.py [--preset quick]

The bundled material's truth at 560 nm (mu 0.125 mm, kappa 1.5e-3, g 0.7,
Gamma 2.4), expected (noise-free) integral R and T at the declared 7 percent
accuracy with scale factors up to 1.03, for: the paper's three plates at four
angles; its thinnest plate alone; the three plates at 10 degrees only; the
three plates and a thin one (0.25 mm, h/mu = 2), with its normal-incidence
BTDF shape in the likelihood and without; the thin plate alone (with it).
The virtual rig's exits (every 2.5 degrees in theta, 15 in azimuth), so the
normal-incidence BTDF has 36 rings.  Prints the relative 90 percent widths and
writes results/plates.json and results/plates.png.
"""

import argparse
import dataclasses
import json
import os
import sys

import vsjax
from vsjax._design import Design, compare_designs, plot_designs
from vsjax._posterior import NAMES, SAMPLE_PRESETS
from vsjax._synth import VIRTUAL_EXITS

HERE = os.path.dirname(os.path.abspath(__file__))
TRUTH = dict(mu=0.125, kappa=1.5e-3, g=0.7, gamma=2.4)
PAPER = {"h1.55": 1.55, "h1.98": 1.98, "h3.15": 3.15}
DESIGNS = (
    Design("paper: 3 plates, 10-45 deg", PAPER),
    Design("thinnest paper plate only", {"h1.55": 1.55}),
    Design("3 plates, 10 deg only", PAPER, (10.0,)),
    Design("3 plates + 0.25 mm (h/mu 2)", {**PAPER, "h0.25": 0.25}),
    Design("3 plates + 0.25 mm, integrals only", {**PAPER, "h0.25": 0.25}, joint_shape=False),
    Design("0.25 mm plate only", {"h0.25": 0.25}),
)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=sorted(SAMPLE_PRESETS), default="quick")
    ap.add_argument("--out", default=os.path.join(HERE, "results"))
    args = ap.parse_args(argv)
    settings = SAMPLE_PRESETS[args.preset]
    rows = compare_designs(TRUTH, DESIGNS, settings, exits=VIRTUAL_EXITS, progress=lambda m: print(m, file=sys.stderr, flush=True))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "plates.json"), "w") as f:
        json.dump(dict(truth=TRUTH, preset=args.preset, exits="virtual rig: theta every 2.5, phi every 15 degrees", settings=dataclasses.asdict(settings), vsjax_version=vsjax.__version__,
                       designs=rows), f, indent=1)
    plot_designs(rows).savefig(os.path.join(args.out, "plates.png"), dpi=110)
    print("| design | BTDF shape | " + " | ".join(NAMES) + " | status |")
    print("|---|---|" + "---|" * (len(NAMES) + 1))
    for r in rows:
        print(f"| {r['design']} | {r['shape_plate'] or '-'} | " + " | ".join(f"{100 * r[k]['relative_width90']:.0f} %" for k in NAMES)
              + f" | {r['status']} |")


if __name__ == "__main__":
    main()
