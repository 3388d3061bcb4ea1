"""``python -m svbrdf_tool.cli``: the same as the ``svbrdf-tool`` command."""

from . import main

main()
