rule mesh:
    """Label map -> one raw marching-cubes surface per vertebra and disc (world mm)."""
    input:
        subject_inputs,
    output:
        directory(f"{RESULTS}/{{subject}}/meshes/raw"),
    log:
        f"{RESULTS}/{{subject}}/logs/mesh.log",
    params:
        segmentation=subject_param("segmentation"),
        scheme=subject_param("scheme"),
        discs=subject_param("discs"),
        first_level=subject_param("first_level"),
        label=subject_param("label"),
        config=lambda wildcards: {k: config[k] for k in ("endplates", "meshing", "plausibility")},
    threads: 1
    resources:
        mem_mb=lambda wildcards, input: sizing.mesh_mem_mb(input, SAMPLES[wildcards.subject].scheme),
        runtime=lambda wildcards, input: sizing.mesh_runtime_min(input),
    script:
        "../scripts/mesh.py"
