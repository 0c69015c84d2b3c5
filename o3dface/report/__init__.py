"""The browser report: self-contained HTML pages of a reconstruction, an evaluation or a
batch, with an interactive 3D view (three.js, vendored in vendor/three/ and inlined).
The pages built from results (`pages`) load Open3D when first used; `html` alone does not."""
from .html import BatchRow, Picture, SubjectPage, Table, batch_html, subject_html, write_batch_report, write_subject_report

__all__ = ["BatchRow", "Picture", "SubjectPage", "Table", "batch_html", "subject_html", "write_batch_report",
           "write_subject_report", "evaluation_page", "reconstruction_page"]


def __getattr__(name: str):
    if name in ("evaluation_page", "reconstruction_page"):
        from . import pages
        return getattr(pages, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
