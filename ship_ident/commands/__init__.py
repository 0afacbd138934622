"""Sub-commands of ``ship-ident``; one module each, owning its arguments (see :mod:`ship_ident.cli`)."""
