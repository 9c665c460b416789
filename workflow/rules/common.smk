# Configuration (repository defaults + the user's config, validated), the sample table
# and the input functions. Per-subject rules read paths from SAMPLES by wildcard.
from pathlib import Path

from spineflow import resources as sizing
from spineflow.config import ConfigError, workflow_config
from spineflow.io.outputs import output_root_problem, subject_output_problem
from spineflow.io.samples import RejectedRow, SampleSheetError, read_sample_sheet

REPO = Path(workflow.basedir)
try:
    _merged = workflow_config(config, REPO)
except ConfigError as error:
    raise WorkflowError(str(error))
config.clear()
config.update(_merged)

RESULTS = config["results"].rstrip("/")

try:
    _samples, REJECTED = read_sample_sheet(config["samples"])
except SampleSheetError as error:
    raise WorkflowError(str(error))
for _folder, _what in ((RESULTS, "results folder"),
                       (str(Path(config["report"]["html"]).parent), "report folder"),
                       (str(Path(config["report"]["csv"]).parent), "report folder")):
    _problem = output_root_problem(_folder, _what)
    if _problem:
        raise WorkflowError(_problem)
for _row in REJECTED:
    logger.warning(f"sample sheet row {_row.row} rejected: {_row.reason}")
SAMPLES = {}
for _sample in _samples:
    # a file where the subject's folder belongs, or an unwritable output folder, fails that
    # subject only (listed in the report), before any job could trip over it
    _problem = subject_output_problem(RESULTS, _sample.subject)
    if _problem:
        logger.warning(f"subject {_sample.subject} not run: {_problem}")
        REJECTED.append(RejectedRow(_sample.row, _sample.subject, _problem, "output folder"))
    else:
        SAMPLES[_sample.subject] = _sample
SUBJECTS = sorted(SAMPLES)


wildcard_constraints:
    subject="[A-Za-z0-9][A-Za-z0-9._-]*",


def existing(*paths):
    """Only the files that exist: a missing file is reported by the stage, per subject."""
    return [p for p in paths if p is not None and Path(p).is_file()]


def subject_inputs(wildcards):
    sample = SAMPLES[wildcards.subject]
    return existing(sample.segmentation, sample.discs)


def subject_param(name):
    return lambda wildcards: getattr(SAMPLES[wildcards.subject], name)
