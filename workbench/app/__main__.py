"""``python -m workbench.app``: start the viewer with the same flags as ``dlo workbench``."""

import argparse
import sys

from workbench.app import cli


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m workbench.app", description=cli.DESCRIPTION)
    cli.add_arguments(parser)
    return cli.run(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
