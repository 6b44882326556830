"""The `lifter` node (placeholder until the pipeline lands)."""
import sys


def main(argv=None) -> int:
    print("lifter: not implemented yet", file=sys.stderr)
    return 1
