rule fe:
    """Smoothed surfaces -> FE models remeshed to fe.element_size_mm: the stack (mesh.inp,
    model.inp, mesh.vtu) and one deck per motion segment (segment-<upper>-<lower>/)."""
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
        mem_mb=lambda wildcards, input: sizing.fe_mem_mb(input.smoothed),
        runtime=lambda wildcards, input: sizing.fe_runtime_min(input.smoothed),
    script:
        "../scripts/fe.py"
