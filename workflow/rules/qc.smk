rule qc:
    """QC metrics per structure and variant, viewer data, and the subject's overall status.

    Reads the three mesh stage folders (their manifests and PLYs); writes exactly the files
    the report rule reads (a failed subject gets well-formed empty metrics and view)."""
    input:
        raw=f"{RESULTS}/{{subject}}/meshes/raw",
        smoothed=f"{RESULTS}/{{subject}}/meshes/smoothed",
        conventional=f"{RESULTS}/{{subject}}/meshes/conventional",
        fe=lambda wildcards: [f"{RESULTS}/{wildcards.subject}/fe"] if config["fe"]["enabled"] else [],
    output:
        metrics=f"{RESULTS}/{{subject}}/qc/metrics.csv",
        view=f"{RESULTS}/{{subject}}/qc/view.json",
        manifest=f"{RESULTS}/{{subject}}/qc/manifest.json",
        status=f"{RESULTS}/{{subject}}/status.json",
    log:
        f"{RESULTS}/{{subject}}/logs/qc.log",
    params:
        qc_folder=lambda wildcards, output: str(Path(output.metrics).parent),
        config=lambda wildcards: {k: config[k] for k in ("contact_threshold_mm", "qc")},
    threads: 1
    resources:
        mem_mb=lambda wildcards, input: sizing.qc_mem_mb([input.raw, input.smoothed, input.conventional]),
        runtime=lambda wildcards, input: sizing.qc_runtime_min([input.raw, input.smoothed, input.conventional]),
    script:
        "../scripts/qc.py"


rule report:
    """The cohort report: every subject's QC (failed subjects listed with their reason).

    Its inputs are exactly the per-subject files it reads."""
    input:
        status=expand(f"{RESULTS}/{{subject}}/status.json", subject=SUBJECTS),
        metrics=expand(f"{RESULTS}/{{subject}}/qc/metrics.csv", subject=SUBJECTS),
        view=expand(f"{RESULTS}/{{subject}}/qc/view.json", subject=SUBJECTS),
    output:
        html=report(config["report"]["html"], caption="../report/cohort.rst", category="QC"),
        csv=config["report"]["csv"],
    log:
        "logs/report.log",
    params:
        source=lambda wildcards: RESULTS,  # shown on the page only, never globbed
        subjects=SUBJECTS,
        rejected=[{"subject": r.subject, "row": r.row, "reason": r.reason, "stage": r.stage}
                  for r in REJECTED],
        config=lambda wildcards: {"qc": config["qc"]},
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    localrule: True
    script:
        "../scripts/report.py"
