"""Cohort QC report: a self-contained HTML file with plots, tables and a 3D viewer.

The report reads only what the QC stage wrote per subject (``status.json``,
``qc/metrics.csv``, ``qc/view.json``); it computes nothing from meshes.
"""

from .build import ReportSummary, SubjectQcFiles, build_cohort_report, find_subject_files, json_for_script

__all__ = ["ReportSummary", "SubjectQcFiles", "build_cohort_report", "find_subject_files", "json_for_script"]
