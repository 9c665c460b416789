rule smooth:
    """Selective vertebra smoothing + conventional baseline, then disc smoothing with shared nodes."""
    input:
        raw=f"{RESULTS}/{{subject}}/meshes/raw",
    output:
        smoothed=directory(f"{RESULTS}/{{subject}}/meshes/smoothed"),
        conventional=directory(f"{RESULTS}/{{subject}}/meshes/conventional"),
        interfaces=directory(f"{RESULTS}/{{subject}}/interfaces"),
    log:
        f"{RESULTS}/{{subject}}/logs/smooth.log",
    params:
        config=lambda wildcards: {k: config[k] for k in ("contact_threshold_mm", "smoothing", "discs")},
    threads: 1
    resources:
        mem_mb=lambda wildcards, input: sizing.smooth_mem_mb(input.raw),
        runtime=lambda wildcards, input: sizing.smooth_runtime_min(input.raw),
    script:
        "../scripts/smooth.py"
