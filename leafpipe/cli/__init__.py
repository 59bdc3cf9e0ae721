"""The command line on top of the engine: :func:`main` (in :mod:`.app`) and one module per command group."""

from leafpipe.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
