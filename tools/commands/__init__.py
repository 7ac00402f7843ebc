"""One module per ``hybrid-felan`` subcommand; each defines ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``."""
