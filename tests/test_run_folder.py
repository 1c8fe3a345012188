"""Every built-in scene's run folder can be read back: a two-step run that checkpoints, then
its effective ``scene.toml`` loaded again, the folder read (``flipfem.read``: diagnostics and
field frames), its pictures redrawn (``flipfem plot``) and the run restarted from the folder
for one more step. (A gmsh run's scene.toml held the box-only keys mesh.cells, distortion
and jitter, which loading refuses for gmsh: plot, read and restart all ended in exit 2.)
About 1-20 s a scene; magnetopause on a smaller mesh."""

import numpy as np
import pytest

import flipfem
from flipfem import cli
from flipfem import scene as scn

#: scenes shrunk to keep this test short (the round trip does not depend on the size)
SMALLER = {"magnetopause": ["mesh.cells=[8, 16, 8]"]}


@pytest.mark.parametrize("name", sorted(scn.builtin_scenes()))
def test_run_folder_of_every_builtin_scene_reads_back_plots_and_restarts(name, shared_tmp,
                                                                          comm):
    out = shared_tmp / name
    sets = [a for key in (*SMALLER.get(name, []), "time.max_steps=2",
                          "output.checkpoint_every=2") for a in ("--set", key)]
    assert cli.main(["run", name, "--quiet", "--out", str(out), *sets]) == 0
    comm.Barrier()
    again = scn.load(out / "scene.toml")
    assert again.name == name and again.mesh.kind == scn.load(name).mesh.kind
    run = flipfem.read(out)
    assert list(run.diagnostics["step"]) == [0, 1, 2]
    frames = run.fields()
    assert len(frames.times) >= 1 and np.all(np.isfinite(frames.times))
    comm.Barrier()
    if comm.rank == 0:
        assert cli.main(["plot", str(out)]) == 0
    comm.Barrier()
    assert cli.main(["run", "--restart", str(out), "--quiet", "--set", "time.max_steps=3"]) == 0
    comm.Barrier()
    assert list(flipfem.read(out).diagnostics["step"]) == [0, 1, 2, 3]
    assert flipfem.read(out).summary["status"] == "finished"
