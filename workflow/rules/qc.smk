rule qc:
    """QC metrics per structure and variant, viewer data, and the subject's overall status."""
    input:
        raw=f"{RESULTS}/{{subject}}/meshes/raw",
        smoothed=f"{RESULTS}/{{subject}}/meshes/smoothed",
        conventional=f"{RESULTS}/{{subject}}/meshes/conventional",
        fe=lambda wildcards: [f"{RESULTS}/{wildcards.subject}/fe"] if config["fe"]["enabled"] else [],
    output:
        qc=directory(f"{RESULTS}/{{subject}}/qc"),
        status=f"{RESULTS}/{{subject}}/status.json",
    log:
        f"{RESULTS}/{{subject}}/logs/qc.log",
    params:
        subject_folder=lambda wildcards: f"{RESULTS}/{wildcards.subject}",
        config=lambda wildcards: {"qc": config["qc"]},
    threads: 1
    resources:
        mem_mb=lambda wildcards, input: sizing.qc_mem_mb([input.raw, input.smoothed, input.conventional]),
        runtime=lambda wildcards, input: sizing.qc_runtime_min([input.raw, input.smoothed, input.conventional]),
    script:
        "../scripts/qc.py"


rule report:
    """The cohort report: every subject's QC (failed subjects listed with their reason)."""
    input:
        status=expand(f"{RESULTS}/{{subject}}/status.json", subject=SUBJECTS),
        qc=expand(f"{RESULTS}/{{subject}}/qc", subject=SUBJECTS),
    output:
        html=report(config["report"]["html"], caption="../report/cohort.rst", category="QC"),
        csv=config["report"]["csv"],
    log:
        "logs/report.log",
    params:
        results=lambda wildcards: RESULTS,
        subjects=SUBJECTS,
        rejected=[{"subject": r.subject, "row": r.row, "reason": r.reason} for r in REJECTED],
        config=lambda wildcards: {"qc": config["qc"]},
    threads: 1
    resources:
        mem_mb=2000,
        runtime=30,
    localrule: True
    script:
        "../scripts/report.py"
