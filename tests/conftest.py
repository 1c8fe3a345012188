"""Shared fixtures. Every test is rank-agnostic: it runs serially and under mpirun.

The tests of :data:`LONG_TESTS` are marked ``long`` here (the test files stay as they are):
``make test-fast`` leaves them out (``-m "not slow and not long"``); ``make test``, which CI
runs, runs them all.
"""

import gc
import os

import pytest
from mpi4py import MPI

#: The long tests of the default suite, marked ``long`` (an entry names a test function, all
#: of its parameters, or a file): the test functions whose calls, all parameters and setup
#: included, took 1 s or more in ``pytest --durations=0`` of the serial suite on the 2-core
#: machine (2026-12-24, load average 4: 1018 s in all, of which 93 such functions took 922 s;
#: test_mhd's field-heat test from a later run, 4 s); the wheel, venv and example tests of
#: test_packaging.py and test_api.py (25 s, measured alone); and the tests that share a
#: module fixture or a cached run with one of those (left out, they would pay its cost). A
#: test of more than a second or so belongs here, so that ``make test-fast`` stays under two
#: minutes; tests/test_packaging.py checks that every entry names tests that exist.
LONG_TESTS = (
    "tests/test_api.py::test_the_example_runs",
    "tests/test_checkpoint.py::test_restart_is_bit_identical",
    "tests/test_checkpoint.py::test_the_reader_joins_a_new_fields_file_begun_by_a_restart",
    "tests/test_checkpoint.py::test_restart_on_another_number_of_ranks",
    "tests/test_cli.py::test_check_ok_and_override",
    "tests/test_cli.py::test_run_writes_the_run_folder",
    "tests/test_compat.py::test_unsupported_versions_stop_with_one_line",
    "tests/test_control.py::test_control_keeps_grid_contributions",
    "tests/test_control.py::test_positivity_for_concentrated_particles",
    "tests/test_control_scenes.py::test_contact_moves_1000_steps_sharp_and_mass_exact",
    "tests/test_control_scenes.py::test_rayleigh_taylor_density_ratio_100_with_control",
    "tests/test_demos.py::test_demo_on_two_ranks",
    "tests/test_demos.py::test_demo_serial_and_two_ranks_agree",
    "tests/test_diagnostics_cost.py::test_helicity_only_on_its_rows",
    "tests/test_distorted.py::test_alfven_wave_oblique_on_a_distorted_mesh",
    "tests/test_distorted.py::test_confined_eddy_keeps_kinetic_energy_on_a_distorted_mesh",
    "tests/test_distorted.py::test_field_loop_on_a_distorted_mesh",
    "tests/test_distorted.py::test_free_stream_is_preserved_on_a_distorted_mesh",
    "tests/test_distorted.py::"
    "test_kelvin_helmholtz_growth_of_the_seeded_response_on_a_distorted_mesh",
    "tests/test_distorted.py::test_kelvin_helmholtz_seeded_growth_on_a_distorted_mesh",
    "tests/test_distorted.py::test_fast_and_slow_waves_on_a_distorted_mesh[slow-jitter]",
    "tests/test_distorted.py::test_fast_and_slow_waves_on_a_distorted_mesh[slow-sine]",
    "tests/test_distorted.py::test_field_loop_3d_on_a_distorted_mesh",
    "tests/test_distorted.py::test_mhd_kelvin_helmholtz_growth_on_a_jittered_mesh",
    "tests/test_distorted.py::test_mhd_kelvin_helmholtz_growth_on_a_sine_distorted_mesh",
    "tests/test_distorted.py::test_resistive_decay_on_a_distorted_mesh",
    "tests/test_distorted.py::test_rayleigh_taylor_growth_rate_on_a_distorted_mesh",
    "tests/test_distorted.py::test_sound_wave_phase_speed_and_order_on_a_distorted_mesh",
    "tests/test_distorted.py::test_tearing_mode_on_a_distorted_mesh",
    "tests/test_distorted.py::test_uniform_field_free_stream_on_a_distorted_mesh",
    "tests/test_docs.py::test_every_cited_path_exists",
    "tests/test_free_stream.py",
    "tests/test_vacuum.py",
    "tests/test_shocks.py::test_brio_wu_against_athena",
    "tests/test_shocks.py::test_the_cell_by_cell_measurement_agrees_with_the_columns_on_the_box",
    "tests/test_distorted.py::test_sod_on_a_distorted_mesh",
    "tests/test_distorted.py::test_noh_cylindrical_on_a_distorted_mesh",
    "tests/test_shocks.py::test_ryu_jones_2a_against_athena",
    "tests/test_extremes.py::test_alfven_wave_at_beta_0_0001",
    "tests/test_extremes.py::test_confined_eddy_at_courant_number_128",
    "tests/test_extremes.py::test_confined_eddy_at_courant_number_32",
    "tests/test_extremes.py::test_confined_eddy_kinetic_energy_rises_little_at_courant_number_32",
    "tests/test_extremes.py::test_confined_eddy_on_cells_of_aspect_ratio_50",
    "tests/test_extremes.py::test_field_loop_at_beta_0_0001",
    "tests/test_extremes.py::test_ideal_harris_sheet_does_not_tear_faster_than_s_1e5",
    "tests/test_extremes.py::test_kelvin_helmholtz_one_particle_per_cell",
    "tests/test_extremes.py::test_kelvin_helmholtz_one_particle_per_cell_lumped_mass",
    "tests/test_extremes.py::test_oblique_sound_wave_on_cells_of_aspect_ratio_50",
    "tests/test_extremes.py::test_rayleigh_taylor_density_ratio_1000_with_control",
    "tests/test_extremes.py::test_sound_wave_along_cells_of_aspect_ratio_50",
    "tests/test_extremes.py::test_uniform_flow_at_mach_0_001_stays_quiet",
    "tests/test_extremes.py::test_uniform_flow_one_particle_per_cell_lumped_mass_stays_quiet",
    "tests/test_extremes.py::test_uniform_flow_one_particle_per_cell_stays_quiet",
    "tests/test_failures.py::test_empty_vertex_is_a_clean_exit_3",
    "tests/test_failures.py::test_kill_9_leaves_readable_output",
    "tests/test_failures.py::test_sigterm_checkpoints_and_restarts",
    "tests/test_full_disk.py::test_a_run_that_fills_the_disk_stops_cleanly_and_restarts",
    "tests/test_field_loop_3d.py::test_field_loop_3d_axial_component",
    "tests/test_field_loop_3d.py::test_field_loop_3d_galilean_invariance",
    "tests/test_field_loop_3d.py::test_field_loop_3d_moving_loop_on_any_number_of_ranks",
    "tests/test_field_loop_3d.py::test_field_loop_3d_solenoidal_and_energy",
    "tests/test_fuzz.py::test_mutated_scene_runs_or_is_refused_cleanly",
    "tests/test_fuzz.py::test_scene_at_bounds_and_extremes_sample",
    "tests/test_gmshmesh.py::test_scripts_reproduce_ready_meshes",
    "tests/test_gmshmesh.py::test_structured_from_cells_errors",
    "tests/test_gmshmesh.py::test_structured_from_cells_recovers_scrambled_grid",
    "tests/test_halo.py::test_deep_cell_halo_filter_equals_collective_passes",
    "tests/test_health.py::test_a_clean_run_has_no_warnings_under_strict",
    "tests/test_health.py::test_a_run_retried_at_every_step_warns_and_strict_fails",
    "tests/test_hydro.py::test_confined_eddy_keeps_kinetic_energy_10_turnovers",
    "tests/test_hydro.py::test_confined_eddy_keeps_kinetic_energy_2_turnovers",
    "tests/test_hydro.py::test_conservation_periodic_box_200_steps",
    "tests/test_hydro.py::test_kelvin_helmholtz_growth_and_galilean_invariance",
    "tests/test_hydro.py::test_rayleigh_taylor_growth_rate",
    "tests/test_hydro.py::test_ringing_instability_grows_without_hourglass_control",
    "tests/test_hydro.py::test_ringing_instability_stays_quiet",
    "tests/test_hydro.py::test_sound_wave_phase_speed_and_order",
    "tests/test_kinematic.py::test_rotation_converges_at_second_order",
    "tests/test_kinematic.py::test_rotation_field_grows_linearly_and_keeps_bz",
    "tests/test_kinematic.py::test_rotation_helicity_identities",
    "tests/test_kinematic.py::test_scene_rejects_bad_kinematic_keys",
    "tests/test_layers.py::test_no_import_runs_upward",
    "tests/test_magnetopause.py::test_differential_rotation_parallel_current_and_helicity",
    "tests/test_meshio.py::test_a_meshio_scene_checks_and_runs_two_steps",
    "tests/test_meshio.py::test_meshio_reads_every_field_at_every_time_as_flipfem_read_does",
    "tests/test_magnetopause.py::test_run_writes_the_latitude_results",
    "tests/test_magnetopause.py::test_scene_checks_and_local_theory",
    "tests/test_mhd.py::test_field_loop_is_galilean_invariant",
    "tests/test_mhd.py::test_magnetic_rayleigh_taylor_growth_and_stabilisation",
    "tests/test_mhd.py::test_mhd_kelvin_helmholtz_growth_stability_and_boost",
    "tests/test_mhd.py::test_mhd_kelvin_helmholtz_nonlinear_peak_is_galilean_invariant",
    "tests/test_mhd.py::test_the_cycle_returns_its_field_energy_loss_as_heat",
    "tests/test_mpi_sync.py::test_synchronisations_of_one_step",
    "tests/test_natural.py::test_pull_back_inverts_push_forward",
    "tests/test_natural.py::test_walk_locate_from_far_cells",
    "tests/test_packaging.py::test_the_installed_command_lists_and_checks_the_scenes",
    "tests/test_packaging.py::test_the_installed_command_stops_on_a_missing_module",
    "tests/test_packaging.py::test_the_long_tests_exist",
    "tests/test_packaging.py::test_the_wheel_declares_what_pip_may_install",
    "tests/test_packaging.py::test_the_wheel_holds_the_package_scenes_and_meshes",
    "tests/test_particle_ids.py::test_a_restart_keeps_the_ids_on_any_number_of_ranks",
    "tests/test_particle_ids.py::test_particles_h5_columns_and_attributes",
    "tests/test_particle_ids.py::test_the_ids_change_no_number_of_a_run",
    "tests/test_particles.py::test_box_locate_long_jumps",
    "tests/test_particles.py::test_exchange_in_place_is_keep_then_append",
    "tests/test_particles.py::test_fast_locate_matches_newton_walk",
    "tests/test_plot.py::test_plot_redraws_from_snapshots_and_from_fields",
    "tests/test_plot.py::test_run_writes_the_three_pictures",
    "tests/test_plot.py::test_slice_of_a_3d_run",
    "tests/test_preconditioner.py::test_assembled_jacobian_approximation_is_close",
    "tests/test_preconditioner.py::test_schur_preconditioner_gives_the_same_step",
    "tests/test_preconditioner.py::test_schur_preconditioner_with_the_smoother_gives_the_same_step",
    "tests/test_residual.py::test_compiled_residual_equals_reference",
    "tests/test_resistive.py::test_resistive_decay_of_a_sine_field_converges_at_second_order",
    "tests/test_resistive.py::test_tearing_mode_grows_at_the_resistive_eigenvalue",
    "tests/test_run_folder.py::"
    "test_run_folder_of_every_builtin_scene_reads_back_plots_and_restarts",
    "tests/test_scene.py::test_bad_input_exit_2_one_line_naming_key",
    "tests/test_scene.py::test_bad_input_in_a_real_process_has_no_traceback",
    "tests/test_shapes.py::test_ngp_is_own_cell",
    "tests/test_shapes.py::test_partition_of_unity",
    "tests/test_shapes.py::test_trilinear_gradient_vs_finite_differences",
    "tests/test_shapes.py::test_trilinear_reproduces_positions",
    "tests/test_shocks.py::test_the_artificial_viscosity_heats_and_keeps_the_energy",
    "tests/test_shocks.py::test_brio_wu_keeps_its_normal_field",
    "tests/test_shocks.py::test_sod_plateau_and_convergence",
    "tests/test_shocks.py::test_sedov_blast_radius_symmetry_and_undisturbed_gas",
    "tests/test_shocks.py::test_noh_planar_plateau_shock_and_wall_heating",
    "tests/test_shocks.py::test_noh_cylindrical_plateau_radius_and_wall_heating",
    "tests/test_shocks.py::test_saltzman_piston_shock_stays_planar_on_the_skewed_mesh",
    "tests/test_tradeoff.py::test_one_tiny_loop_case_end_to_end",
    "tests/test_viscosity.py::test_sod_with_the_tensor_viscosity_is_close_to_the_scalar_one",
    "tests/test_user_path.py",
    "tests/test_transfer.py::test_deposited_totals_equal_particle_totals",
    "tests/test_transfer.py::test_linear_velocity_round_trip_is_exact",
    "tests/test_transfer.py::test_mass_matrix_from_gauss_points_is_the_fe_mass_matrix",
    "tests/test_transfer.py::test_squared_cell_deposit_is_the_sum_of_squared_weights",
    "tests/test_waves.py::test_alfven_wave_converges_at_second_order",
    "tests/test_waves.py::test_alfven_wave_oblique_32_cells_per_wavelength",
    "tests/test_waves.py::test_alfven_wave_truly_oblique_3d",
    "tests/test_waves.py::test_alfven_wave_without_the_start_mismatch_does_not_beat",
    "tests/test_waves.py::test_eigenvectors_solve_linearised_ideal_mhd",
    "tests/test_waves.py::test_fast_and_slow_waves_oblique_2d",
)


def is_long(nodeid: str, entries=LONG_TESTS) -> bool:
    """Whether the test ``nodeid`` is one of ``entries`` (a node id, with any parameters, or
    a prefix ending at a file or class)."""
    return any(nodeid == e or nodeid.startswith((e + "[", e + "::")) for e in entries)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Mark the long tests, before ``-m`` selects on the marks (hence tryfirst)."""
    for item in items:
        if is_long(item.nodeid):
            item.add_marker(pytest.mark.long)


#: serial runs: a full garbage collection after every this many tests (see _collect_and_sync)
SERIAL_COLLECT_EVERY = 25
_tests_run = [0]


@pytest.fixture(autouse=True)
def _collect_and_sync():
    """Free PETSc objects and keep ranks in step after each test (as DOLFINx's own suite).

    Under MPI a full collection after every test, on every rank at the same point: a PETSc
    object left to Python's own collector would be destroyed at a different moment on each
    rank. Serially nothing can get out of step, and a full collection of this suite's heap
    (numba's and DOLFINx's objects) costs about 0.35 s: after every test that was 300 of the
    serial suite's 1250 s (pytest --durations=0, 2026-12-25). There the interpreter's own
    collector runs, and a full collection every SERIAL_COLLECT_EVERY tests bounds what the
    cycles between PETSc objects and their Python contexts hold."""
    yield
    _tests_run[0] += 1
    if MPI.COMM_WORLD.size > 1 or _tests_run[0] % SERIAL_COLLECT_EVERY == 0:
        gc.collect()
    MPI.COMM_WORLD.Barrier()


def child_env(**extra: str) -> dict[str, str]:
    """The environment of a child process that runs flipfem serially or under its own
    ``mpirun``: one numba thread, Open MPI allowed as root, waiting ranks yielding their core
    (more ranks than cores spin otherwise), ``extra`` on top; without the MPI world of an
    mpirun'd pytest, which the child must not join."""
    env = dict(os.environ, NUMBA_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", OMPI_MCA_mpi_yield_when_idle="1", **extra)
    for k in [k for k in env if k.startswith(("OMPI_COMM_WORLD", "PMIX_", "OMPI_MCA_ess"))]:
        del env[k]
    return env


@pytest.fixture
def comm():
    return MPI.COMM_WORLD


@pytest.fixture
def shared_tmp(tmp_path_factory, comm):
    """A temporary folder that is the same on every rank."""
    path = tmp_path_factory.mktemp("shared") if comm.rank == 0 else None
    return comm.bcast(path, root=0)
