"""Entry point of the ``kneesim`` console script.

Each sub-command lives in its own module exposing ``add_parser(subparsers)``, which registers
the sub-command and sets ``func`` (called with the parsed args, returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from kneesim import __version__

# Sub-command modules, imported when the parser is built.
SUBCOMMANDS = ("loads", "simulate", "build_surrogate", "reproduce", "inspect", "wear", "montecarlo")


class CliError(Exception):
    """A user error: printed as ``kneesim: error: ...`` with exit code 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kneesim",
        description="Dynamic simulation of total knee replacement contact (EF and Kriging surrogate).",
    )
    parser.add_argument("--version", action="version", version=f"kneesim {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMANDS:
        try:
            module = importlib.import_module(f"kneesim.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"kneesim.cli.{name}":
                continue  # sub-command not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"kneesim: error: {for_command_line(str(exc))}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, SystemError) as exc:
        # Ctrl-C: no traceback. Outputs are staged and committed whole (kneesim._output_dir).
        # Inside a compiled call it can arrive wrapped in a SystemError (dynamics.compiled.interrupt_in)
        if isinstance(exc, SystemError):
            from kneesim.dynamics.compiled import interrupt_in

            if interrupt_in(exc) is None:
                raise
        print("\nkneesim: interrupted", file=sys.stderr)
        return 130


# Python-API spellings in library messages -> the options that say the same on the command line
_CLI_SPELLINGS = (("units='mm'", "--units mm"), ("units='m'", "--units m"),
                  ("BuildSettings: n_candidates", "--candidates"), ("BuildSettings: n_initial", "--initial"))


def for_command_line(message: str) -> str:
    """``message`` (often a library error's) with Python-API spellings the CLI user cannot type
    replaced by the option that says the same (``units='m'`` -> ``--units m``)."""
    for api, cli in _CLI_SPELLINGS:
        message = message.replace(api, cli)
    return message


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
