"""Cohort QC report: a self-contained HTML file with plots, tables and a 3D viewer."""

from .build import ReportSummary, build_cohort_report, json_for_script
from .view import subject_qc, subject_view, write_subject_qc

__all__ = ["ReportSummary", "build_cohort_report", "json_for_script", "subject_qc",
           "subject_view", "write_subject_qc"]
