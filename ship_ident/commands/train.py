"""``ship-ident train``: not implemented yet."""
import sys


def register(sub):
    p = sub.add_parser('train', help='(not implemented yet)')
    p.set_defaults(func=run)


def run(args):
    print('ship-ident train: not implemented yet', file=sys.stderr)
    return 3
