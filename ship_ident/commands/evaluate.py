"""``ship-ident evaluate``: not implemented yet."""
import sys


def register(sub):
    p = sub.add_parser('evaluate', help='(not implemented yet)')
    p.set_defaults(func=run)


def run(args):
    print('ship-ident evaluate: not implemented yet', file=sys.stderr)
    return 3
