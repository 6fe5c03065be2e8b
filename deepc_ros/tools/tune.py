"""`deepc_tune` executable (not implemented yet)."""

import sys

from deepc_ros._unimplemented import not_implemented


def main(argv=None) -> int:
    """Entry point."""
    return not_implemented("deepc_tune")


if __name__ == "__main__":
    sys.exit(main())
