"""The ``simulator`` node: not implemented yet."""
import sys


def main(args=None):
    print('ship_ident simulator: not implemented yet', file=sys.stderr)
    return 3


if __name__ == '__main__':
    sys.exit(main())
