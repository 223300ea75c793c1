"""The `vsjax` command line: the only module that prints or exits.

`--json` prints exactly one JSON document on stdout; progress and logs go to
stderr.  Invalid arguments or data exit with status 2 and a message that names
the field and its allowed range.
"""

import argparse
import csv
import json
import math
import sys
import time

from ._presets import PRESETS

EXIT_USAGE = 2

_FORWARD_FIELDS = {
    # name: (type, default, help)
    "thickness": (float, None, "plate thickness h, mm (> 0)"),
    "n": (float, None, "host refractive index (>= 1)"),
    "mu": (float, None, "mean free path between interactions, mm (> 0)"),
    "kappa": (float, None, "probability that an interaction absorbs, [0, 1]"),
    "g": (float, None, "phase-function asymmetry parameter, (-1, 1)"),
    "gamma": (float, 1.5, "phase-function exponent Gamma (> 0; 1.5 = Henyey-Greenstein)"),
    "incidence": (float, 0.0, "incidence angle in air, degrees, [0, 90)"),
    "front": (str, "smooth", "front face: smooth, beckmann:ALPHA or ggx:ALPHA"),
    "back": (str, "smooth", "back face: smooth, beckmann:ALPHA or ggx:ALPHA"),
    "photons": (int, None, "photons to follow (default: from the preset)"),
    "steps": (int, None, "most steps per photon (default: from the preset)"),
    "seed": (int, 0, "random seed (common random numbers)"),
    "precision": (str, "float64", "float32 or float64"),
}


class UsageError(Exception):
    """Bad arguments or data: exit status 2 with this message."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def _surface(spec: str, field: str):
    """`smooth`, `beckmann:ALPHA` or `ggx:ALPHA` -> a face."""
    from ._interface import Rough, Smooth
    from ._relief import GGX, Beckmann

    kind, _, arg = spec.strip().lower().partition(":")
    if kind == "smooth" and not arg:
        return Smooth()
    if kind in ("beckmann", "ggx"):
        try:
            alpha = float(arg)
        except ValueError:
            raise UsageError(f"{field} = {spec!r}: the roughness after '{kind}:' must be a number in (0, 2]") from None
        if not (0 < alpha <= 2):
            raise UsageError(f"{field} = {spec!r}: roughness {alpha:g} is outside the allowed range (0, 2]")
        return Rough(Beckmann(alpha) if kind == "beckmann" else GGX(alpha))
    if kind == "table":
        raise UsageError(f"{field} = {spec!r}: tabulated reliefs are not implemented yet; allowed: smooth, beckmann:ALPHA, ggx:ALPHA")
    raise UsageError(f"{field} = {spec!r} is not a surface; allowed: smooth, beckmann:ALPHA, ggx:ALPHA")


def _settings(case: dict, preset: str) -> dict:
    from ._version import __version__

    return {**case, "preset": preset, "vsjax_version": __version__, "engine": "recycled-lane MC, forced first collision"}


def _run_forward(case: dict, preset: str) -> dict:
    from . import forward

    p = PRESETS[preset]
    photons = case["photons"] if case.get("photons") is not None else p.photons
    steps = case["steps"] if case.get("steps") is not None else p.steps
    if case["precision"] not in ("float32", "float64"):
        raise UsageError(f"precision = {case['precision']!r}; allowed: float32, float64")
    for name in ("thickness", "n", "mu", "kappa", "g"):
        if case.get(name) is None:
            raise UsageError(f"{name} is required ({_FORWARD_FIELDS[name][2]})")
    front, back = _surface(case["front"], "front"), _surface(case["back"], "back")
    case = {**case, "photons": photons, "steps": steps}
    try:
        est = forward(
            case["thickness"], case["n"], case["mu"], case["kappa"], case["g"], case["gamma"], case["incidence"],
            photons=photons, steps=steps, seed=case["seed"], precision=case["precision"], front=front, back=back,
        )
    except ValueError as err:
        raise UsageError(str(err)) from None
    out = {}
    for key in ("R", "T", "R_specular", "T_direct", "A", "residual"):
        out[key] = float(getattr(est, key))
        out[f"{key}_stderr"] = float(getattr(est, f"{key}_stderr"))
    out["steps_per_photon"] = float(est.steps_per_photon)
    out["settings"] = _settings(case, preset)
    return out


def _read_cases(path: str, defaults: dict) -> list[dict]:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(line for line in f if not line.lstrip().startswith("#")))
    except OSError as err:
        raise UsageError(f"--cases {path}: {err.strerror}") from None
    if not rows:
        raise UsageError(f"--cases {path}: no rows")
    unknown = set(rows[0]) - set(_FORWARD_FIELDS)
    if unknown:
        raise UsageError(f"--cases {path}: unknown columns {sorted(unknown)}; allowed: {sorted(_FORWARD_FIELDS)}")
    cases = []
    for i, row in enumerate(rows, start=2):
        case = dict(defaults)
        for name, text in row.items():
            text = (text or "").strip()
            if text == "":
                continue
            kind = _FORWARD_FIELDS[name][0]
            try:
                value = kind(text)
            except ValueError:
                raise UsageError(f"--cases {path}, row {i}, column {name}: {text!r} is not a {kind.__name__}") from None
            if kind is float and not math.isfinite(value):
                raise UsageError(f"--cases {path}, row {i}, column {name}: {text!r} is not finite")
            case[name] = value
        cases.append((i, case))
    return cases


def _print_human(result: dict):
    for key in ("R", "T", "R_specular", "T_direct", "A", "residual"):
        print(f"{key:>11} = {result[key]:.6f} +/- {result[key + '_stderr']:.6f}")
    print(f"{'steps':>11} = {result['steps_per_photon']:.1f} per photon")


def _forward(args) -> int:
    defaults = {name: getattr(args, name) for name in _FORWARD_FIELDS}
    if args.cases:
        results = []
        for row, case in _read_cases(args.cases, defaults):
            t0 = time.perf_counter()
            try:
                results.append(_run_forward(case, args.preset))
            except UsageError as err:
                raise UsageError(f"--cases {args.cases}, row {row}: {err}") from None
            print(f"case {len(results)} (row {row}) done in {time.perf_counter() - t0:.2f} s", file=sys.stderr)
        if args.json:
            print(json.dumps(results))
        else:
            for r in results:
                _print_human(r)
                print()
        return 0
    result = _run_forward(defaults, args.preset)
    if args.json:
        print(json.dumps(result))
    else:
        _print_human(result)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vsjax", description="Volume-scattering parameters of translucent plates (Monte Carlo, JAX).")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    fwd = sub.add_parser("forward", help="one forward model of a plate (R, T, ... with standard errors)")
    for name, (kind, default, text) in _FORWARD_FIELDS.items():
        fwd.add_argument(f"--{name}", type=kind, default=default, help=text)
    fwd.add_argument("--preset", choices=sorted(PRESETS), default="standard", help="photons and steps (see README)")
    fwd.add_argument("--cases", metavar="FILE.csv", help="evaluate many cases: one column per option, one row per case")
    fwd.add_argument("--json", action="store_true", help="print one JSON object (a list with --cases) on stdout")
    fwd.set_defaults(func=_forward)
    return parser


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        return args.func(args)
    except UsageError as err:
        print(f"vsjax: error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
