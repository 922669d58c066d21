"""``mrhil`` subcommands owned by plant_sim (one module each, exposing ``add_subparser``)."""
