"""The meshes every distorted-mesh twin test runs on: a scene of the test's choice, its
[mesh] table replaced by one of these.

Box scenes keep their cells and size and get a map of their interior vertices (the scene's
``mesh.distortion``, a sine map, or ``mesh.jitter``, a random perturbation), at two
amplitudes each. The gmsh meshes of ``meshes/`` replace the box altogether: the sine-walled
channel (2D, periodic both ways), the annulus sector (2D, walls all round) and the
sine-walled duct (3D, periodic every way). None of these cells is a parallelogram
(parallelepiped).

    MESHES_2D, MESHES_3D: name -> the mesh (for the parametrisations)
    load(scene, mesh, overrides): the scene on that mesh
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from flipfem import scene as scn

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class FixtureMesh:
    name: str
    dim: int
    #: overrides of a box scene's mesh, or None for a gmsh file
    box: tuple[str, ...] | None = None
    file: str | None = None
    periodic: tuple[bool, ...] = ()

    @property
    def walls(self) -> bool:
        """Some face of the mesh is a wall (a uniform flow or field would cross it)."""
        return self.box is None and not all(self.periodic)


MESHES_2D = {m.name: m for m in (
    FixtureMesh("box", 2, box=()),
    FixtureMesh("sine", 2, box=("mesh.distortion=0.45",)),
    FixtureMesh("sine_weak", 2, box=("mesh.distortion=0.2",)),
    FixtureMesh("jitter", 2, box=("mesh.jitter=0.1",)),
    FixtureMesh("jitter_weak", 2, box=("mesh.jitter=0.05",)),
    FixtureMesh("channel", 2, file="meshes/curved_channel_16x8.msh", periodic=(True, True)),
    FixtureMesh("annulus", 2, file="meshes/annulus_sector_8x8.msh", periodic=(False, False)),
)}

MESHES_3D = {m.name: m for m in (
    FixtureMesh("box", 3, box=()),
    FixtureMesh("sine", 3, box=("mesh.distortion=0.45",)),
    FixtureMesh("jitter", 3, box=("mesh.jitter=0.1",)),
    FixtureMesh("duct", 3, file="meshes/curved_duct_8x4x4.msh",
                periodic=(True, True, True)),
)}


def load(scene: str, mesh: FixtureMesh, overrides=()) -> scn.Scene:
    """``scene`` (a built-in name or a file) with ``overrides`` on ``mesh``. On a gmsh mesh
    the scene's [mesh] table is replaced whole and overrides of ``mesh.*`` are dropped (a
    gmsh file fixes the cells and the size)."""
    if mesh.box is not None:
        return scn.load(scene, [*overrides, *mesh.box])
    path = scn.resolve(scene)
    raw = tomllib.loads(path.read_text())
    origins = scn.apply_overrides(raw, [o for o in overrides if not o.startswith("mesh.")])
    raw["mesh"] = {"kind": "gmsh", "dim": mesh.dim, "file": str(ROOT / mesh.file),
                   "periodic": list(mesh.periodic)}
    return scn.validate(raw, str(path), base_dir=path.parent, origins=origins,
                        default_name=path.stem)
