"""``python -m snnctl.cli``: the ``snnctl`` command."""

from snnctl.cli.main import console_main

console_main()
