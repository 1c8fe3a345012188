"""The initial state against the walls (a box's planes, a mesh file's curved faces): a
magnetic field normal to a perfectly conducting wall, or a velocity into a free-slip wall,
would be removed at the start without a word (the projection, the step's wall rows); the
scene refuses it with one line naming the wall, the quantity, its largest value and the
boundary kind that allows it."""

from pathlib import Path

import pytest

from flipfem import cli
from flipfem import scene as scn

#: a Brio-Wu tube with walls at its ends
TUBE = ["mesh.cells=[16, 2]", "mesh.size=[2.0, 0.25]", "mesh.periodic=[false, true]",
        "particles.per_cell=[2, 2]"]


def _refused(over, *words, name="brio_wu"):
    with pytest.raises(scn.SceneError) as e:
        scn.load(name, over)
    text = str(e.value)
    assert "\n" not in text
    for w in words:
        assert w in text, (w, text)
    return text


def test_a_field_normal_to_the_end_walls_is_refused_naming_the_wall():
    text = _refused(TUBE, "initial (shock_tube)", "magnetic field", "wall x = min (x = 0)",
                    "B.n reaches 0.75", "allowed: x periodic (mesh.periodic)")
    assert "u.n" not in text
    # the other end, where the tube starts at x = -1
    _refused([*TUBE, "mesh.origin=[-1.0, 0.0]", "initial.field_x=0",
              "initial.velocity_right=-2.5"],
             "velocity", "wall x = max (x = 1)", "u.n reaches 2.5", "free-slip")


def test_the_same_tube_with_periodic_ends_is_accepted():
    s = scn.load("brio_wu", [*TUBE, "mesh.periodic=[true, true]"])
    assert s.initial.params["field_x"] == 0.75
    # and with walls once nothing crosses them: B_x = 0, at rest
    scn.load("brio_wu", [*TUBE, "initial.field_x=0"])


def test_a_velocity_into_a_wall_is_refused(tmp_path, capsys, comm):
    """(Every built-in scene holds its walls: tests/test_scene.py loads them all.)"""
    path = comm.bcast(tmp_path / "flow.toml" if comm.rank == 0 else None, root=0)
    if comm.rank == 0:
        path.write_text('[mesh]\ncells = [4, 4]\nperiodic = [true, false]\n'
                        '[initial]\nkind = "uniform"\nvelocity = [0.3, -0.2]\n'
                        '[particles]\nper_cell = [2, 2]\n')
    comm.Barrier()
    _refused([], "initial (uniform)", "velocity crosses the wall y = min (y = 0)",
             "u.n reaches 0.2", "allowed: y periodic", name=path)
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    if comm.rank == 0:
        assert len(err.splitlines()) == 1 and "wall y = min" in err, err
    scn.load(path, ["initial.velocity=[0.3, 0.0]"])         # along the wall: accepted
    scn.load(path, ["mesh.periodic=[true, true]"])         # no wall there: accepted


@pytest.mark.parametrize("field_x, scale, refused", [(1e-12, 1.0, False), (1e-8, 1.0, True),
                                                     (1e-7, 1e6, False), (1e-3, 1e6, True)])
def test_the_tolerance_is_relative_to_the_field(field_x, scale, refused):
    """B.n is allowed up to 1e-10 of the largest |B|, whatever the field's units."""
    over = [*TUBE, f"initial.field_x={field_x!r}", f"initial.field_y_left={scale!r}",
            f"initial.field_y_right={-scale!r}"]
    if refused:
        _refused(over, "B.n reaches")
    else:
        scn.load("brio_wu", over)


def test_the_curved_walls_of_a_mesh_file_are_checked_at_their_vertices(tmp_path, comm):
    """A gmsh mesh's walls are checked against their own normals: the built-in
    curved_channel's uniform flow crosses its sine walls (u.n up to 0.19 of |u| at x = Lx,
    where the wall's slope is largest) once y is not periodic, so that is refused (the
    scene itself is periodic both ways); the annulus sector with walls all round is
    refused a uniform flow and accepts the gas at rest."""
    _refused(["mesh.periodic=[true, false]"], "initial (uniform)",
             "velocity crosses the wall y = min", "u.n reaches 0.19", "allowed: y periodic",
             name="curved_channel")
    scn.load("curved_channel")
    mesh = Path(__file__).resolve().parent.parent / "meshes" / "annulus_sector_8x8.msh"
    path = comm.bcast(tmp_path / "annulus.toml" if comm.rank == 0 else None, root=0)
    if comm.rank == 0:
        path.write_text(f'[mesh]\nkind = "gmsh"\ndim = 2\nfile = "{mesh}"\n'
                        '[initial]\nkind = "uniform"\nvelocity = [1.0, 0.0]\n')
    comm.Barrier()
    _refused([], "initial (uniform)", "velocity crosses the wall", name=path)
    scn.load(path, ["initial.velocity=[0.0, 0.0]"])
