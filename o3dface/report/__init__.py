"""The browser report: self-contained HTML pages of a reconstruction, an evaluation or a
batch, with an interactive 3D view (three.js, vendored in vendor/three/ and inlined)."""
from .html import BatchRow, Picture, SubjectPage, Table, batch_html, subject_html, write_batch_report, write_subject_report
from .pages import evaluation_page, reconstruction_page

__all__ = ["BatchRow", "Picture", "SubjectPage", "Table", "batch_html", "subject_html", "write_batch_report",
           "write_subject_report", "evaluation_page", "reconstruction_page"]
