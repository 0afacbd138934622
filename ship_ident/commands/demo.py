"""``ship-ident demo``: not implemented yet."""
import sys


def register(sub):
    p = sub.add_parser('demo', help='(not implemented yet)')
    p.set_defaults(func=run)


def run(args):
    print('ship-ident demo: not implemented yet', file=sys.stderr)
    return 3
