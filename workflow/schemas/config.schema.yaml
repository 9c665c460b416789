$schema: "https://json-schema.org/draft/2020-12/schema"
description: spineflow configuration (defaults in config/config.yaml)
type: object
additionalProperties: false
properties:
  samples:
    type: string
    minLength: 1
    description: sample sheet (TSV), relative to the working directory
  results:
    type: string
    minLength: 1
  report:
    type: object
    additionalProperties: false
    properties:
      html: {type: string, minLength: 1}
      csv: {type: string, minLength: 1}
    required: [html, csv]
  endplates:
    enum: [disc, vertebra, ignore]
  plausibility:
    enum: [fail, warn]
    description: an implausible label map fails the subject (fail) or only gets a note (warn)
  meshing:
    type: object
    additionalProperties: false
    properties:
      min_fragment_fraction: {type: number, minimum: 0, maximum: 1}
      min_structure_voxels: {type: integer, minimum: 1}
      fill_cavities: {type: boolean}
      conform_disc_contacts: {type: boolean}
    required: [min_fragment_fraction, min_structure_voxels, fill_cavities, conform_disc_contacts]
  fe:
    type: object
    additionalProperties: false
    properties:
      enabled: {type: boolean}
      element: {enum: [C3D4, C3D10]}
      tetgen_switches: {type: string, pattern: "Y"}
      element_size_mm:
        anyOf:
          - {type: "null"}
          - {type: number, exclusiveMinimum: 0}
          - type: array
            minItems: 1
            items:
              type: object
              additionalProperties: false
              required: [labels, value]
              properties:
                labels: {type: array, items: {type: integer}, minItems: 2, maxItems: 2}
                value: {type: number, exclusiveMinimum: 0}
      remesh:
        type: object
        additionalProperties: false
        properties:
          hausdorff_fraction: {type: number, exclusiveMinimum: 0, maximum: 1}
          gradation: {type: number, minimum: 1}
          min_size_mm: {type: number, exclusiveMinimum: 0}
          thin_wall_factor: {type: number, exclusiveMinimum: 0}
          ridge_angle_deg: {type: number, exclusiveMinimum: 0, maximum: 180}
          repair_rounds: {type: integer, minimum: 0}
          repair_radius_mm: {type: number, exclusiveMinimum: 0}
          keep_below_edge_ratio: {type: number, minimum: 0}
          keep_rim_rings: {type: integer, minimum: 0}
          flip_below_deg: {type: number, minimum: 0, maximum: 60}
        required: [hausdorff_fraction, gradation, min_size_mm, thin_wall_factor, ridge_angle_deg,
                   repair_rounds, repair_radius_mm, keep_below_edge_ratio, keep_rim_rings,
                   flip_below_deg]
      models:
        type: array
        minItems: 1
        uniqueItems: true
        items: {enum: [stack, segments]}
      peel_slivers_below_deg: {type: number, minimum: 0, maximum: 60}
      optimise_tets: {type: boolean}
      check_tolerance_mm: {type: number, exclusiveMinimum: 0}
      min_shared_fraction: {type: number, minimum: 0, maximum: 1}
      load_n: {type: number, exclusiveMinimum: 0}
      materials:
        type: object
        additionalProperties: false
        properties:
          bone: {type: object, additionalProperties: false,
             properties: {youngs_modulus_mpa: {type: number, exclusiveMinimum: 0},
                          poisson_ratio: {type: number, minimum: 0, exclusiveMaximum: 0.5},
                          source: {type: string}},
             required: [youngs_modulus_mpa, poisson_ratio]}
          disc: {type: object, additionalProperties: false,
             properties: {youngs_modulus_mpa: {type: number, exclusiveMinimum: 0},
                          poisson_ratio: {type: number, minimum: 0, exclusiveMaximum: 0.5},
                          source: {type: string}},
             required: [youngs_modulus_mpa, poisson_ratio]}
        required: [bone, disc]
    required: [enabled]
  contact_threshold_mm:
    description: endplate contact distance by vertebra label, mm (level table; schema from spineflow.levels)
    type: array
  smoothing:
    description: >-
      vertebra smoothing presets (schema from spineflow.smoothing.params.SMOOTHING_SCHEMA;
      the bounded_fairing method's quality step: relax_iterations and relax_rescue_iterations
      integers >= 0, relax_step in (0, 1], relax_feature_angle_deg, relax_guard_angle_deg,
      relax_rescue_angle_deg and relax_rescue_angle_max_deg in (0, 180), the max at least the
      rescue angle, relax_needle_angle_deg in [0, 60))
    type: object
  discs:
    description: >-
      disc smoothing presets (schema from spineflow.discs.conforming.DISC_CONFIG_SCHEMA; the
      same relax_* keys for the conforming method, and relax_needle_angle_deg in [0, 60))
    type: object
  qc:
    type: object
    additionalProperties: false
    properties:
      thresholds:
        description: metric -> {warn_above, fail_above, warn_below, fail_below, abs, variants}
        type: object
      view_faces_per_structure: {type: integer, minimum: 100}
      report_3d_subjects: {type: integer, minimum: 0}
    required: [thresholds, view_faces_per_structure, report_3d_subjects]
required: [samples, results, report, endplates, plausibility, meshing, contact_threshold_mm, smoothing,
           discs, qc]
