"""``python -m service.cli``: the ``grasp-service`` command."""

from service.cli import main

main()
