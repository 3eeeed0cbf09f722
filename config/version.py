"""msapr's version, as installed (``importlib.metadata``): written into every manifest,
checkpoint, report and exported model."""

from importlib.metadata import PackageNotFoundError, version

try:
    MSAPR_VERSION = version("msapr")
except PackageNotFoundError:  # running from a source tree that is not installed
    MSAPR_VERSION = "0+unknown"
