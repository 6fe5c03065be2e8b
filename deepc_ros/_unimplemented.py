"""Placeholder entry point for executables whose issue has not landed yet."""

import sys


def not_implemented(name: str) -> int:
    """Tell the user plainly that `name` is not built yet; exit code 2."""
    print(f"{name}: not implemented yet (see the open issues)", file=sys.stderr)
    return 2
