# spineflow defaults. A user's config needs only `samples:`; every other key defaults
# from this file and is validated by workflow/schemas/config.schema.yaml.

# Sample sheet (TSV): columns subject, segmentation, optional scheme, optional discs,
# and for scheme binary first_level (required) and optional label.
# Relative paths inside the sheet resolve against the sheet's folder; the sheet path
# itself resolves against the working directory (--directory).
samples: config/samples.tsv

# Where per-subject outputs go (relative to the working directory).
results: results

# Cohort report outputs.
report:
  html: reports/cohort_qc.html
  csv: reports/cohort_metrics.csv

# SPINEPS endplate voxels (200 + X): join their disc 100 + X ("disc", as the paper),
# the nearest vertebra ("vertebra"), or are dropped ("ignore"). Endplates whose disc is
# not in the image join the nearest vertebra under "disc".
endplates: disc

# Plausibility checks before meshing (README, "Plausibility checks"): vertebra centroids in
# cranio-caudal order along world S, neighbour spacing, each disc between its vertebrae,
# volumes for the level, one label made of several stacked bodies. "fail" (default): any
# finding fails the subject with a one-line reason; "warn": it becomes a note in status.json.
plausibility: fail

meshing:
  # 26-connected fragments smaller than this fraction of a structure's largest
  # component are noise and dropped (recorded); larger components are kept as shells.
  min_fragment_fraction: 0.05
  # Structures with fewer voxels than this are not meshed (recorded in the manifest).
  min_structure_voxels: 100
  # Fill cavities enclosed inside a structure before meshing.
  fill_cavities: true
  # Give each disc the touching vertebra's own triangles where the two marching-cubes
  # triangulations of their shared voxel faces differ (ambiguous cubes resolved differently;
  # cube-centre disc vertices with no vertebra node are removed), so every contact vertex of
  # the raw disc is a raw vertebra vertex.
  conform_disc_contacts: true

# ---- This file is the only home of every default; the package resolves it, never merges
# defaults of its own (workflow/schemas/config.schema.yaml and the package's section schemas
# say what each key may hold).
# contact_threshold_mm: the paper's Table 2 contact distance by vertebra label, in mm: a
# vertebra vertex within it of the adjacent disc is an endplate contact vertex (every vertebra
# preset's `endplate` mask), a disc vertex within it of a vertebra is the paper preset's
# interface, and QC's distance-defined interface zone uses it. A level table: rows
# {labels: [first, last], value}; a label takes the first row holding it, else the nearest
# row (so a one-label row placed first overrides that label).
contact_threshold_mm:
- labels: [5, 7]
  value: 0.6
- labels: [8, 16]
  value: 0.7
- labels: [17, 23]
  value: 0.8
# smoothing: vertebra presets. `preset` picks one; `overrides: {LABEL: {param: value}}` changes
# single labels. A parameter is one value or a level table of rows {labels: [first, last], value}
# (a label outside every row takes the nearest row). `paper` = the paper's Table 2 (Approach 3c);
# `default` = bounded fairing (see README); `conventional` = HC Laplace x10 baseline.
# discs: disc presets (`paper` = Taubin, 5 % dilation, nearest-vertex snapping, Taubin post-pass;
# `default` = conforming interface with exact shared nodes).
# qc.thresholds: metric -> {warn_above, fail_above, warn_below, fail_below, abs, variants};
# see docs/qc-metrics.md. view_faces_per_structure: decimation of the report's 3D view;
# report_3d_subjects: how many subjects (worst first) get an embedded 3D view.
smoothing:
  preset: default
  presets:
    paper:
      method: selective_laplace
      order: taubin_first
      taubin_lambda:
      - labels: [5, 14]
        value: 0.5
      - labels: [15, 23]
        value: 0.6
      taubin_mu:
      - labels: [5, 14]
        value: -0.53
      - labels: [15, 23]
        value: -0.63
      taubin_iterations: 30
      endplate_lambda:
      - labels: [5, 15]
        value: 0.2
      - labels: [16, 21]
        value: 0.15
      - labels: [22, 23]
        value: 0.2
      endplate_iterations: 80
    default:
      method: bounded_fairing
      bound_voxels: 0.5
      rim_weight: 1.0
      data_weight: 0.003
      # on the disc-facing patch the pull toward raw counts moves along the patch axis in
      # voxels of the finest spacing ('mm': as on the walls): thick axial slices otherwise
      # keep the endplate terraced (benchmarks/fidelity.py --cases sweep)
      patch_data_units: voxel
      fairing_passes: 2
      volume_tolerance: 0.01
      # the first pass fairs the disc-facing patch along the normals of a Taubin copy
      normals_taubin_lambda: 0.5
      normals_taubin_mu: -0.53
      normals_taubin_iterations: 10
      # solver stops: largest move in one iteration, in voxels (earlier passes, last pass);
      # measured by benchmarks/fidelity.py against 30 Taubin iterations and 1e-3 voxel:
      # endplate means within 0.001 mm
      normals_pass_tolerance_voxels: 0.01
      solver_tolerance_voxels: 0.002
      solver_max_iterations: 500
      # faces turned over or collapsed to under this fraction of their raw area (seen along
      # the raw normal) are pulled back toward raw, halving the move each round
      flip_repair_area_ratio: 0.01
      flip_repair_rounds: 30
      # triangle-quality step after fairing (spineflow.smoothing.relaxation): tangential
      # relaxation on the faired surface, rims/ridges sharper than the feature angle and patch
      # borders slide only along themselves; 0 iterations: off. No move may lower a vertex's
      # smallest face angle below the guard angle (or below what it was); then the rescue steps
      # free the corners of faces still below the rescue angle (or turned over), and a local
      # search moves the corners of those still below relax_rescue_angle_deg. A surface's
      # rescue angle is its raw marching-cubes triangles' smallest angle within [rescue angle,
      # rescue angle max]: 20 deg on cubic voxels, 11.8 on 1 x 1 x 3.3 mm (higher pulls rims)
      relax_iterations: 6
      relax_step: 0.8
      relax_feature_angle_deg: 35.0
      relax_guard_angle_deg: 15.0
      relax_rescue_iterations: 3
      relax_rescue_angle_deg: 10.0
      relax_rescue_angle_max_deg: 20.0
      # then the corners of triangles still below this angle, turned over or folded flat, move
      # along the faired surface (then within bound_voxels of raw) to widen their fans: corners
      # no disc shares and inner vertices of a disc-facing patch (ragged borders; 0: off)
      relax_needle_angle_deg: 5.0
    conventional: {method: hc_laplace, hc_iterations: 10}
  overrides: {}
discs:
  preset: default
  presets:
    paper:
      method: paper
      taubin_lambda: 0.5
      taubin_mu: -0.53
      iterations: 30
      dilation: 0.05
      post_iterations: 10
      max_displacement_voxels: null
      penetration_tolerance: 0.05
      repair_rounds: 0
      unfold_steps: 20
      conform_faces: false
      relax_iterations: 0
      relax_step: 0.8
      relax_feature_angle_deg: 35.0
      relax_guard_angle_deg: 15.0
      relax_rescue_iterations: 3
      relax_rescue_angle_deg: 10.0
      relax_rescue_angle_max_deg: 10.0
      relax_needle_angle_deg: 0.0
    default:
      method: conforming
      taubin_lambda: 0.5
      taubin_mu: -0.53
      iterations: 10
      dilation: 0.0
      post_iterations: 0
      max_displacement_voxels: 0.5
      penetration_tolerance: 0.05
      repair_rounds: 3
      # then flipped or zero-area faces are unfolded: half of these steps halve their free
      # corners' move from raw, the rest take Laplace steps (conforming only)
      unfold_steps: 20
      conform_faces: true
      # the same quality step on the disc's own vertices (shared nodes held); 0: off
      relax_iterations: 6
      relax_step: 0.8
      relax_feature_angle_deg: 35.0
      relax_guard_angle_deg: 15.0
      relax_rescue_iterations: 3
      relax_rescue_angle_deg: 10.0
      relax_rescue_angle_max_deg: 20.0
      # after it, the free corners of triangles still below this angle (deg), turned over or
      # folded flat, move on the disc's smoothed surface (then within max_displacement_voxels of
      # raw) to widen them (one vertex's move changes only its fan); 0: off
      relax_needle_angle_deg: 5.0
qc:
  thresholds:
    boundary_edges: {fail_above: 0}
    nonmanifold_edges: {fail_above: 0}
    nonmanifold_vertices: {warn_above: 0}
    inconsistent_edges: {fail_above: 0}
    components: {warn_above: 1}
    volume_mm3: {fail_below: 0}
    zero_area_faces:
      fail_above: 0
      variants: [smoothed]
    folded_faces:
      fail_above: 0
      variants: [smoothed]
    flipped_faces:
      fail_above: 0
      variants: [smoothed]
    self_intersecting_faces:
      warn_above: 0
      fail_above: 20
      variants: [smoothed]
    volume_change_pct:
      abs: true
      warn_above: 2.0
      fail_above: 5.0
      variants: [smoothed]
    max_distance_to_raw_mm:
      warn_above: 2.0
      fail_above: 4.0
      variants: [smoothed]
    # triangle quality for finite elements (docs/qc-metrics.md, "Triangle quality")
    min_angle_deg:
      warn_below: 5.0
      fail_below: 1.0
      variants: [smoothed]
    min_angle_p1_deg:
      warn_below: 10.0
      variants: [smoothed]
    max_aspect_ratio:
      warn_above: 20.0
      variants: [smoothed]
    interface_shared_fraction: {warn_below: 1.0, fail_below: 0.95}
    interface_max_gap_mm: {warn_above: 0.05, fail_above: 0.5}
    interface_penetrating_vertices: {fail_above: 0}
    interface_duplicate_collapses: {fail_above: 0}
    interface_zero_area_faces: {fail_above: 0}
    interface_flipped_faces: {fail_above: 0}
    interface_boundary_edges: {fail_above: 0}
    interface_nonmanifold_edges: {fail_above: 0}
    interface_min_face_angle_deg: {warn_below: 5.0, fail_below: 1.0}
  view_faces_per_structure: 1500
  report_3d_subjects: 8

# Finite-element model per subject (results/{subject}/fe/): one conforming tetrahedral mesh of
# all vertebrae and discs (TetGen through the `tetgen` package, AGPL-3.0), mesh.inp, model.inp
# (CalculiX/Abaqus), mesh.vtu. `enabled: false` turns the stage off.
fe:
  enabled: true
  element: C3D4            # or C3D10 (quadratic, midside nodes shared along interfaces)
  tetgen_switches: pq1.5/10YQ   # must keep the surface (Y)
  # element_size_mm: target edge length (mm) of the FE model's surfaces; the FE stage remeshes
  # all surfaces of a subject together to it (contact patches once, rims kept), the smoothed
  # meshes stay as they are. A number or a level table (rows {labels: [first, last], value}
  # by vertebra label; a disc takes the level of the vertebra above it); null keeps the
  # smoothed triangles (voxel-sized elements).
  element_size_mm: 2.25
  remesh:                  # MMGS surface remeshing to element_size_mm
    hausdorff_fraction: 0.2  # largest distance to the smoothed surface MMGS aims at, x size
    gradation: 1.3         # largest size ratio of adjacent edges
    min_size_mm: 0.3       # shortest edge (thin walls, curvature, repairs)
    thin_wall_factor: 1.0  # a vertex's size is at most this times its wall thickness or gap
    ridge_angle_deg: 80.0  # edges sharper than this (normals apart) stay ridges
    repair_rounds: 4       # rounds keeping the smoothed triangles around crossings
    repair_radius_mm: 3.0  # kept within this distance (x the round) of a crossing
    # smoothed triangles whose target size, lowered by a thin wall or a narrow gap, is below
    # this x their own mean edge (MMGS would only refine them) are kept as they are; 0: none
    keep_below_edge_ratio: 1.0
    # where such a kept triangle touches a rim, the smoothed triangles within this many rings
    # of that rim node are kept on every patch there (both sides of the rim wedge); 0: none
    keep_rim_rings: 2
    # after MMGS: an edge of a triangle whose smallest angle is below this (deg) is flipped
    # inside its patch where the quad is nearly flat (10 deg bend at most) and the flip
    # widens it; 0: none
    flip_below_deg: 10.0
  models: [stack, segments]  # stack: all structures in fe/; segments: fe/segment-<upper>-<lower>/
  peel_slivers_below_deg: 10.0  # remove flat tets on free surfaces below this angle (0: off)
  optimise_tets: true      # then MMG3D swaps/moves slivers away inside each structure (surface kept)
  check_tolerance_mm: 0.001     # a boundary triangle this close to another structure is contact
  min_shared_fraction: 0.999    # the pre-solver check fails a contact below this shared area
  load_n: 500.0            # axial compression of model.inp (N)
  materials:               # linear elastic, MPa
    bone: {youngs_modulus_mpa: 12000.0, poisson_ratio: 0.3,
           source: "cortical bone, Shirazi-Adl et al. 1986, Spine 11(9):914-927"}
    disc: {youngs_modulus_mpa: 4.2, poisson_ratio: 0.45,
           source: "annulus ground substance, Shirazi-Adl et al. 1986, Spine 11(9):914-927"}
