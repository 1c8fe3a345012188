# # Differential rotation of magnetic flux tubes at a magnetopause-like shear layer
#
# The application of Brackbill's FLIP3D MHD paper: the solar wind flows past the
# magnetosphere fastest at the equator and not at all over the poles, so the Kelvin-Helmholtz
# instability of the magnetopause is strongest in the low-latitude boundary layer, and the
# vortices it rolls up have their axis along the magnetic field. The flux tubes are rotated at
# the equator and not at the poles: they are twisted ("differential rotation", Moffatt 1978).
# The paper asks whether reconnection is enhanced in three dimensions even when the vorticity
# is parallel to the field.
#
# The scene (flipfem/problems/scenes/magnetopause.toml,
# flipfem/problems/conditions/magnetopause.py): the tanh layer U = (V0/2) tanh(y/a) f(z) e_x, V0 =
# 1, a = 0.1, across a uniform field B0 e_z, B0 = 0.2, with the drive f = cos^2(pi z / L_z) (1 at
# the equator z = 0, 0 at the poles z = +-L_z/2, the periodic seam of z: a perfectly conducting wall
# cannot carry the normal field); x periodic (one wavelength of k a = 0.4446), walls at |y| = 5 a.
# Seeded with the fastest eigenmode of the equatorial layer, the same at every latitude. The
# momentum is in equilibrium, the induction equation is not: dB_x/dt = B0 dU/dz winds the tubes up.
#
# What the run writes (flipfem/run/latitude.py), and what this demo reads back:
#
# - latitude.png / latitude_growth.csv: the growth rate of the mode coefficient of v_y in
#   each latitude band beside the local linear theory (the eigenvalue of the layer with
#   shear V0 f(z));
# - magnetopause.png and the diagnostics columns: the normal flux through the layer's
#   mid-plane Phi_n = (1/2) int |B_y| dx dz, int J . B, int B . omega and int A . B per
#   hemisphere, the rms parallel current and vorticity;
# - helicity_budget.png (H(t) - H(0) against the resistive change; the wall terms are zero);
# - slices.png (equatorial and meridional planes: density, J . B, B_y, lines of B) and
#   fields.xdmf for ParaView.
#
# Run: `python demos/demo_differential_rotation.py [folder]` (or under
# `mpirun -n 2 python -m mpi4py`). With `CI` set: 8 x 8 x 16 cells, a box long in z
# (L_z = 16), to t = 2 (24 s of CPU on one core). Without it: the scene as shipped,
# 16 x 32 x 16 cells, L_z = 8, to t = 4 (203 CPU-s on one core). Measured at 32 x 64 x 32
# cells, 524,288 particles: 3,671 CPU-s, 1.9 GB, the same equatorial rate to 0.1 %. The
# production size 64^3 (`flipfem run magnetopause --set mesh.cells=[64,64,64]`) has 8 x those
# cells: at least 8 CPU-hours, not run here (docs/validation.md, "Magnetopause shear layer",
# gives the measured costs and results on this machine).

import json
import os
import sys
from pathlib import Path

import numpy as np
from mpi4py import MPI

from flipfem import scene as scn
from flipfem.run import io, simulation

# ## Parameters
CI = bool(os.environ.get("CI"))
out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/demo_differential_rotation")
overrides = (["mesh.cells=[8, 8, 16]", "mesh.size=[1.413222062, 1.0, 16.0]",
              "mesh.origin=[0.0, -0.5, -8.0]", "time.end=2.0", "time.dt=0.1"] if CI else [])
scene = scn.load("magnetopause", overrides)

# ## The run: it writes every figure itself
summary = simulation.run(scene, str(out), quiet=True)

# ## The answer, read back from the run folder
res = json.loads((out / "latitude.json").read_text())
d = io.read_diagnostics(out / "diagnostics.csv")
zeta = np.array(res["zeta"])
amp = np.array(res["amplitude_at_t1"])
eq = len(zeta) // 2
p = scene.initial.params
Lx = scene.mesh.size[0]
kinematic = p["field"] ** 2 * p["shear_speed"] * Lx * d["time"][-1] * np.tanh(
    0.5 * scene.mesh.size[1] / p["width"])
h = np.flatnonzero(np.isfinite(d["helicity"]))[-1]    # the last row of output.helicity_every
if MPI.COMM_WORLD.rank == 0:
    print(summary)
    print(f"equatorial growth rate {res['equatorial_fitted']:.4f} over [{res['t0']:.3g}, "
          f"{res['t1']:.3g}], local linear theory {res['equatorial_theory']:.4f} "
          f"({res['equatorial_error']:+.2%})")
    print("latitude, drive f, local theory, fitted rate, |a| at the window's end:")
    for j in range(eq, len(zeta)):
        print(f"  {zeta[j]:6.2f}  {res['drive'][j]:.3f}  {res['theory'][j]:.4f}  "
              f"{res['fitted'][j]:.4f}  {amp[j]:.3e}")
    print(f"at t = {d['time'][-1]:.3g}: int J.B north {d['jdotb_north'][-1]:.4g} (kinematic "
          f"winding B0^2 V0 Lx t tanh(Ly/2a) = {kinematic:.4g}), south "
          f"{d['jdotb_south'][-1]:.4g}; int A.B at t = {d['time'][h]:.3g} north "
          f"{d['helicity_north'][h]:.4g}, south {d['helicity_south'][h]:.4g}, box "
          f"{d['helicity'][h]:.3g}; normal flux through "
          f"the mid-plane {d['normal_flux'][-1]:.3g} (max |B_y| {d['normal_field_max'][-1]:.3g}"
          f" = {d['normal_field_max'][-1] / p['field']:.3g} B0); max div B "
          f"{np.max(d['divb']):.1e}")
    (out / "result.txt").write_text(f"{res['equatorial_fitted']:.10f}\n")

# ## Verification
north = zeta >= -1e-12
assert np.all(np.diff(amp[north]) < 0), "the amplitude falls toward the poles"
assert abs(res["equatorial_error"]) < 0.05
assert np.max(d["divb"]) < 1e-10
