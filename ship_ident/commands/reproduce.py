"""``ship-ident reproduce``: not implemented yet."""
import sys


def register(sub):
    p = sub.add_parser('reproduce', help='(not implemented yet)')
    p.set_defaults(func=run)


def run(args):
    print('ship-ident reproduce: not implemented yet', file=sys.stderr)
    return 3
