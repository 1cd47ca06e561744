"""`iol-gen` and `python -m toolchain`: the command line, started so that Ctrl-C is handled from the
first moment. Importing the command line loads SymPy, CasADi and NumPy (most of the start-up time);
an interrupt during that prints one line and exits 130, as one during a command does."""
from __future__ import annotations

import sys


def main() -> int:
    try:
        from .cli import main as command_line
    except KeyboardInterrupt:
        print("iol-gen: interrupted", file=sys.stderr)
        return 130
    return command_line()


if __name__ == "__main__":
    sys.exit(main())
