"""Finite-element models: one conforming tetrahedral mesh per subject.

- :mod:`.assembly`: the smoothed vertebra and disc surfaces as one node numbering, each
  disc-vertebra contact one set of shared triangles.
- :mod:`.tetra`: TetGen (``tetgen`` package, AGPL-3.0) per structure with the surface
  kept (``Y``), merged on the shared nodes; C3D4 orientation, optional C3D10.
- :mod:`.check`: the pre-solver conformity check (unshared interfaces, duplicate nodes).
- :mod:`.quality`: dihedral angles, inverted tets, per-structure QC.
- :mod:`.writers`: ``mesh.inp`` (Abaqus/CalculiX), ``model.inp`` (ready-to-run deck),
  ``mesh.vtu`` (meshio).
- :mod:`.solver`: runs CalculiX ``ccx`` and reads reaction forces and displacements.
- :mod:`.stage`: the per-subject FE stage the workflow runs.
"""
