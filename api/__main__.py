"""``python -m msapr``: the ``msapr`` command."""

from msapr.cli.app import main

main()
