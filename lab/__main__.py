"""``python -m telegrasp.lab``: the ``telegrasp`` command."""

from telegrasp.lab.cli import main

main()
