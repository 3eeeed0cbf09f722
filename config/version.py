"""msapr's version: written into every manifest, checkpoint, report and exported model.

The one place it is set; pyproject.toml reads it from here (setuptools' ``attr:``, parsed
without importing), so the installed metadata and this constant cannot disagree.
"""

MSAPR_VERSION = "0.2.0"
