"""How a run degraded while it ran: the warnings of its end (summary.json, run.log, stderr;
``flipfem run --strict`` makes them exit status 3).

A run that finishes can still have gone wrong quietly: steps that converged only after their
dt was halved again and again, particles whose internal energy fell to zero or below, totals
that a conservative scene should keep and did not. :class:`RunHealth` counts them over the
run (a restart goes on from the checkpoint's counts) and :meth:`RunHealth.warnings` names
each one that passed its threshold:

- retries: more than RETRY_FRACTION of the steps were retried at dt/2 (at least
  RETRY_MIN_STEPS of them); the smallest dt a step ended with is given against the largest;
- non-positive energies: any particle with e_p <= 0 after a step (the step, and the most
  particles in one step);
- mass: the particles' total mass off its start by more than MASS_DRIFT relative (the FLIP
  cycle, the particle shifting and the particle control keep it to round-off);
- div B: the projected field's relative divergence (after the step's projection, magnetic
  scenes) above the projection's bound DIVB_TOL (:mod:`flipfem.field.projection`) at any step:
  its solve did not reach the bound (strongly distorted or curvilinear cells);
- energy: in a scene whose totals are conserved (terms hydro and magnetic only, no prescribed
  flow) the total (kinetic + internal + magnetic) energy off its start by more than
  ENERGY_DRIFT relative. Walls that remove a normal velocity take energy inelastically, and
  the particle-grid cycle's magnetic loss is returned as heat only with
  ``solver.field_heating``: the default Kelvin-Helmholtz run loses 1.8e-3, below the bound.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from flipfem.field.projection import DIVB_TOL

#: retried steps, as a fraction of the steps, above which a run warns
RETRY_FRACTION = 0.1
#: ... and at least this many retried steps
RETRY_MIN_STEPS = 3
#: relative drift of the total mass above which a run warns
MASS_DRIFT = 1e-10
#: relative drift of the total energy above which a conservative scene warns
ENERGY_DRIFT = 1e-2
#: the terms whose scenes conserve the particles' total energy
CONSERVATIVE_TERMS = frozenset({"hydro", "magnetic"})


@dataclass
class RunHealth:
    """The counts of a run (all ranks hold the same: the step's figures are global)."""

    steps: int = 0
    retried_steps: int = 0
    retries: int = 0
    dt_min: float = float("inf")
    dt_max: float = 0.0
    nonpositive_steps: int = 0
    nonpositive_most: int = 0
    nonpositive_first: int = -1
    mass0: float | None = None
    energy0: float | None = None
    divb_max: float = 0.0
    divb_step: int = -1

    def start(self, totals: dict) -> None:
        """The run's start totals (a restart keeps those of the run it continues)."""
        if self.mass0 is None:
            self.mass0 = float(totals["mass"])
            self.energy0 = float(totals["total"])

    def record(self, step: int, info: dict, divb: float | None = None) -> None:
        """One step's figures (:meth:`flipfem.run.simulation.Simulation.advance`) and, in
        magnetic scenes, the relative div B of its projected field."""
        if divb is not None and divb > self.divb_max:
            self.divb_max, self.divb_step = float(divb), step
        self.steps += 1
        retries = int(info.get("retries", 0))
        self.retries += retries
        self.retried_steps += retries > 0
        dt = float(info["dt"])
        self.dt_min, self.dt_max = min(self.dt_min, dt), max(self.dt_max, dt)
        bad = int(info.get("nonpositive_energies", 0))
        if bad:
            self.nonpositive_steps += 1
            self.nonpositive_most = max(self.nonpositive_most, bad)
            if self.nonpositive_first < 0:
                self.nonpositive_first = step

    def warnings(self, scene, totals: dict) -> list[str]:
        """The lines of the thresholds this run passed, at its ``totals`` now."""
        out = []
        if (self.retried_steps >= RETRY_MIN_STEPS
                and self.retried_steps > RETRY_FRACTION * self.steps):
            out.append(f"{self.retried_steps} of {self.steps} steps were retried at a smaller "
                       f"dt ({self.retries} retries; dt from {self.dt_max:.3g} down to "
                       f"{self.dt_min:.3g}): lower time.cfl or time.dt, or look at the "
                       "mesh (thin or tangling cells)")
        if self.nonpositive_steps:
            out.append(f"particles with a non-positive internal energy after "
                       f"{self.nonpositive_steps} steps (first step {self.nonpositive_first}, "
                       f"at most {self.nonpositive_most} in a step)")
        if self.divb_max > DIVB_TOL:
            out.append(f"div B reached {self.divb_max:.2e} (relative) at step "
                       f"{self.divb_step}, above the projection's bound {DIVB_TOL:g}: its solve "
                       "did not get there (strongly distorted or curvilinear cells?)")
        if self.mass0:
            drift = float(totals["mass"]) / self.mass0 - 1.0
            if abs(drift) > MASS_DRIFT:
                out.append(f"the total mass drifted by {drift:+.2e} (relative; bound "
                           f"{MASS_DRIFT:g})")
        conservative = (set(scene.physics.terms) <= CONSERVATIVE_TERMS
                        and not scene.kinematic.enabled)
        if conservative and self.energy0:
            drift = float(totals["total"]) / self.energy0 - 1.0
            if abs(drift) > ENERGY_DRIFT:
                out.append(f"the total energy drifted by {drift:+.2e} (relative; bound "
                           f"{ENERGY_DRIFT:g} for a scene of terms "
                           f"{', '.join(scene.physics.terms)})")
        return out

    def state(self) -> dict:
        """The counts, for a checkpoint (JSON types)."""
        d = asdict(self)
        d["dt_min"] = None if d["dt_min"] == float("inf") else d["dt_min"]
        return d

    @classmethod
    def from_state(cls, state: dict | None) -> RunHealth:
        """The counts of :meth:`state` (None or {}: a new run's)."""
        h = cls(**(state or {}))
        if h.dt_min is None:
            h.dt_min = float("inf")
        return h
