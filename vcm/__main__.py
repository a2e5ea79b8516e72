"""``python -m vcm`` runs the command line."""

from vcm.cli.main import main

main()
