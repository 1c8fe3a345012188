"""3D curvilinear duct: the sine-walled channel of ``curved_channel.py`` extruded along z.

The cross-section x-y is ``curved_channel.build``'s channel (walls y = A sin(2 pi x / Lx +
phase) and the same curve + H); it is extruded by Lz in ``nz`` layers of hexahedra (gmsh
``extrude`` with ``recombine``). The hexahedra are not parallelepipeds: their y faces follow
the sine walls. The xmax side is the xmin side + (Lx, 0, 0), the ymax side the ymin side +
(0, H, 0) and zmax the zmin side + (0, 0, Lz), each to the writer's rounding: the mesh can be
periodic in every direction (flipfem snaps the faces of a periodic direction onto each other).

Logical faces (physical groups of dimension 2): xmin, xmax, ymin (bottom wall), ymax (top
wall), zmin, zmax; cells: "domain".

Usage::

    python meshes/curved_duct.py --out duct.msh --n 8 4 4 --Lz 1
"""

from __future__ import annotations

import argparse
import math
import sys


def build(out_path, n=(8, 4, 4), Lx=2.0 * math.pi, H=1.0, Lz=1.0, A=0.2, phase=0.0,
          npts=65):
    """Write the hexahedral duct mesh (n = (nx, ny, nz) cells)."""
    import gmsh

    nx, ny, nz = (int(v) for v in n)
    if min(nx, ny, nz) < 1:
        raise ValueError(f"n must be positive, got {n}")
    if Lx <= 0 or H <= 0 or Lz <= 0:
        raise ValueError("Lx, H and Lz must be positive")
    if npts < 4:
        raise ValueError("npts must be >= 4")

    def wall_y(k):
        return A * math.sin(2.0 * math.pi * (k % (npts - 1)) / (npts - 1) + phase)

    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("curved_duct")
        geo = gmsh.model.geo
        xs = [Lx * k / (npts - 1) for k in range(npts)]
        bot = [geo.addPoint(xs[k], wall_y(k), 0.0) for k in range(npts)]
        topp = [geo.addPoint(xs[k], wall_y(k) + H, 0.0) for k in range(npts)]
        bottom = geo.addSpline(bot)
        top = geo.addSpline(topp)
        left = geo.addLine(bot[0], topp[0])
        right = geo.addLine(bot[-1], topp[-1])
        loop = geo.addCurveLoop([bottom, right, -top, -left])
        surf = geo.addPlaneSurface([loop])
        for c in (bottom, top):
            geo.mesh.setTransfiniteCurve(c, nx + 1)
        for c in (left, right):
            geo.mesh.setTransfiniteCurve(c, ny + 1)
        geo.mesh.setTransfiniteSurface(surf, "Left", [bot[0], bot[-1], topp[-1], topp[0]])
        geo.mesh.setRecombine(2, surf)
        # the lateral surfaces come in the curve loop's order: bottom, right, top, left
        out = geo.extrude([(2, surf)], 0.0, 0.0, Lz, numElements=[nz], recombine=True)
        geo.synchronize()
        zmax, vol = out[0][1], out[1][1]
        ymin, xmax, ymax, xmin = (out[k][1] for k in range(2, 6))
        for name, tag in (("xmin", xmin), ("xmax", xmax), ("ymin", ymin), ("ymax", ymax),
                          ("zmin", surf), ("zmax", zmax)):
            gmsh.model.setPhysicalName(2, gmsh.model.addPhysicalGroup(2, [tag]), name)
        gmsh.model.setPhysicalName(3, gmsh.model.addPhysicalGroup(3, [vol]), "domain")
        gmsh.model.mesh.generate(3)
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.option.setNumber("Mesh.Binary", 0)
        gmsh.write(str(out_path))
    finally:
        gmsh.finalize()
    return out_path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output .msh file")
    ap.add_argument("--n", type=int, nargs=3, default=[8, 4, 4], metavar=("NX", "NY", "NZ"))
    ap.add_argument("--Lx", type=float, default=2.0 * math.pi, help="period along x")
    ap.add_argument("--H", type=float, default=1.0, help="duct height (y)")
    ap.add_argument("--Lz", type=float, default=1.0, help="duct depth (z)")
    ap.add_argument("--A", type=float, default=0.2, help="wall amplitude")
    ap.add_argument("--phase", type=float, default=0.0, help="wall phase (radians)")
    ap.add_argument("--npts", type=int, default=65, help="spline points per wall")
    a = ap.parse_args(argv)
    build(a.out, n=a.n, Lx=a.Lx, H=a.H, Lz=a.Lz, A=a.A, phase=a.phase, npts=a.npts)


if __name__ == "__main__":
    sys.exit(main())
