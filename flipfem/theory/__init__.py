"""Linear theory (beside the mesh layer; imports nothing of flipfem): the linear MHD
stability of a sheared, magnetized, stratified slab (:mod:`~flipfem.theory.linmhd`, the team's
tool) and its fastest eigenmode sampled for seeding (:mod:`~flipfem.theory.eigenmode`). The
initial conditions above seed from it and the tests compare against it.
"""

#: no public names: the modules of this layer are flipfem's own (the API: docs/api.md)
__all__ = []
