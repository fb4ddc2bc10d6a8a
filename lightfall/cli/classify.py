"""``lightfall classify``: a body in a fluid -> U, Re, I* and its main regime (Sect. 4.1, Fig. 3)."""

from __future__ import annotations

import json

import numpy as np

from lightfall.analysis.plotting import plot_phase_diagram
from lightfall.cli import finite_float
from lightfall.errors import LightfallError
from lightfall.kernels.flags import Motion
from lightfall.physics.bodies import make_body, make_fluid, read_obj
from lightfall.physics.phase import classify_body
from lightfall.physics.regimes import intermittent, tumble_share


def register(sub) -> None:
    p = sub.add_parser(
        "classify",
        help="U, Re, I* and the main regime of a body in a fluid",
        description="Compute the terminal speed U (Eq. 3), Re (Eq. 1), I* (Eq. 2) of a body and "
        "classify its main primitive motion on the Re-I* phase diagram. Sizes in metres.",
    )
    p.add_argument("--shape", help="disk, ellipse, rectangle, leaf or mesh")
    p.add_argument("--diameter", type=finite_float, help="disk diameter d (m)")
    p.add_argument("--length", type=finite_float, help="major in-plane size a (m)")
    p.add_argument("--width", type=finite_float, help="minor in-plane size b (m): the chord")
    p.add_argument("--thickness", type=finite_float, help="thickness h (m)")
    p.add_argument("--density", type=finite_float, help="body density (kg/m^3)")
    p.add_argument("--mass", type=finite_float, help="body mass (kg), instead of a density")
    p.add_argument("--outline", help="leaf/mesh outline: a text file of x y rows (m)")
    p.add_argument("--mesh", help="mesh body: a closed triangle mesh (.obj, m)")
    p.add_argument("--fluid", help="air or water (default water when no explicit fluid numbers)")
    p.add_argument("--fluid-density", type=finite_float, help="fluid density (kg/m^3)")
    p.add_argument("--fluid-viscosity", type=finite_float, help="fluid kinematic viscosity (m^2/s)")
    p.add_argument("--re", type=finite_float, help="give Re directly (overrides the computed one)")
    p.add_argument("--i-star", type=finite_float, help="give I* (disk convention) directly")
    p.add_argument("--regime", help="give the main regime directly (SD, PT, TC, PF, TH, PS)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", metavar="FILE.png", help="draw the phase diagram with the body marked")
    p.set_defaults(func=run)


def _load_outline(path: str) -> np.ndarray:
    try:
        return np.loadtxt(path, delimiter=None if not path.endswith(".csv") else ",", ndmin=2)
    except (OSError, ValueError) as e:
        raise LightfallError(f"--outline: {path!r} could not be read as rows of x y numbers ({e})") from None


def run(args) -> int:

    body = fluid = None
    if args.shape is not None:
        kw = dict(diameter=args.diameter, length=args.length, width=args.width, thickness=args.thickness,
                  density=args.density, mass=args.mass, prefix="--")
        if args.outline:
            kw["outline"] = _load_outline(args.outline)
        if args.mesh:
            kw["vertices"], kw["faces"] = read_obj(args.mesh, "--mesh")
        body = make_body(args.shape, **kw)
        fluid_name = args.fluid
        if fluid_name is None and (args.fluid_density is None or args.fluid_viscosity is None):
            fluid_name = "water"
        fluid = make_fluid(fluid_name, args.fluid_density, args.fluid_viscosity, prefix="--")
    elif args.re is None and args.i_star is None and args.regime is None:
        raise LightfallError("--shape: missing; give a body (--shape ...), or --re and --i-star, or --regime")
    result = classify_body(body, fluid, re=args.re, i_star=args.i_star, regime=args.regime, prefix="--")
    if args.plot:

        plot_phase_diagram(args.plot, result)
    if args.json:
        d = result.as_dict()
        if fluid is not None:
            d["fluid"] = {"name": fluid.name, "density": fluid.density, "kinematic_viscosity": fluid.kinematic_viscosity}
        if body is not None:
            d["shape"] = body.shape
        print(json.dumps(d))
        return 0

    def fmt(x, unit=""):
        return "-" if x is None else f"{x:.4g}{unit}"

    if body is not None:
        print(f"body      {body.shape}, chord L = {body.chord:.4g} m, h = {body.thickness:.4g} m, "
              f"rho_s = {body.density:.4g} kg/m^3, in {fluid.name} (rho_f = {fluid.density:.4g} kg/m^3, "
              f"nu = {fluid.kinematic_viscosity:.4g} m^2/s)")
    print(f"U         {fmt(result.U, ' m/s')}   (terminal descent speed, Eq. 3)")
    print(f"Re        {fmt(result.re)}   (U L / nu, Eq. 1)")
    print(f"I*        {fmt(result.i_star)}   (Eq. 2, the paper's convention for the shape)")
    print(f"I* disk   {fmt(result.i_star_disk)}   (disk-equivalent, what the phase diagram uses)")
    print(f"regime    L{int(result.regime)} {result.regime.name} ({result.regime.long_name}; from the {result.source})")
    if result.source != "override" and result.i_star_disk:
        regime, episode = intermittent(np.log10([result.i_star_disk]), [int(result.regime)])
        if episode[0, 0] > 0:  # near the flutter-tumble line: episodes (docs/design.md §19)
            print(f"episodes  flutter and tumble, about {100 * tumble_share(np.log10(result.i_star_disk)):.0f} % "
                  f"of the fall tumbling (runs as L{int(Motion.TC)} TC)")
    if args.plot:
        print(f"plot      {args.plot}")
    return 0
