# Configuration (repository defaults + the user's config, validated), the sample table
# and the input functions. Per-subject rules read paths from SAMPLES by wildcard.
from pathlib import Path

from spineflow import resources as sizing
from spineflow.config import ConfigError, workflow_config
from spineflow.io.samples import SampleSheetError, read_sample_sheet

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
SAMPLES = {sample.subject: sample for sample in _samples}
SUBJECTS = sorted(SAMPLES)
for _row in REJECTED:
    logger.warning(f"sample sheet row {_row.row} rejected: {_row.reason}")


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
