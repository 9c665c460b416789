rule fe:
    """Smoothed surfaces -> one conforming tetrahedral model: mesh.inp, model.inp, mesh.vtu."""
    input:
        smoothed=f"{RESULTS}/{{subject}}/meshes/smoothed",
        raw=f"{RESULTS}/{{subject}}/meshes/raw",
    output:
        fe=directory(f"{RESULTS}/{{subject}}/fe"),
    log:
        f"{RESULTS}/{{subject}}/logs/fe.log",
    params:
        config=lambda wildcards: config["fe"],
    threads: 1
    resources:
        mem_mb=lambda wildcards, input: sizing.smooth_mem_mb(input.smoothed),
        runtime=lambda wildcards, input: sizing.smooth_runtime_min(input.smoothed),
    script:
        "../scripts/fe.py"
