"""Run reports: one self-contained HTML page per nightly or reconstruction run, written into
the store beside the artifacts it shows and linked from a Prefect markdown artifact.

Kept out of `rovervision/`, whose core stays free of Prefect, pyarrow and the store.
"""

from roverpipeline.reports.nightly import write_nightly_report
from roverpipeline.reports.publish import publish_report, report_after_run
from roverpipeline.reports.reconstruct import write_reconstruct_report

__all__ = [
    "publish_report",
    "report_after_run",
    "write_nightly_report",
    "write_reconstruct_report",
]
