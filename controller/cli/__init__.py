"""``mrhil`` subcommands owned by controller (one module each, exposing ``add_subparser``)."""
