"""The axial field of the differential-rotation problem: a uniform field B0 e_z at rest, the
initial state whose exact kinematic evolution under the prescribed flow
``differential_rotation`` is known (:mod:`flipfem.problems.kinematic`):
B = B0 e_z + r B0 t d_z Omega e_phi."""

from __future__ import annotations

import numpy as np

from flipfem.options import Option
from flipfem.problems.conditions.base import InitialCondition, _density, _pressure, register


def _axial_field_state(p, x, ctx):
    n, d = x.shape
    B = np.zeros((n, d))
    B[:, -1] = p["field"]
    return {"density": np.full(n, p["density"]), "pressure": np.full(n, p["pressure"]),
            "velocity": np.zeros((n, d)), "magnetic_field": B}


register(InitialCondition(
    name="axial_field",
    help="uniform field B0 e_z at rest, uniform rho and p: the flux tube of the kinematic "
         "differential rotation (kinematic.flow = differential_rotation; periodic along z)",
    params=(_density(), _pressure(),
            Option("field", "float", 1.0, "field B0 along z", unit="sqrt(mu0 energy/length^d)")),
    state=_axial_field_state,
    dims=(3,),
    needs=frozenset({"magnetic"}),
))
