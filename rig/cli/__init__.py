"""``mrhil`` subcommands owned by rig (one module each, exposing ``add_subparser``)."""
