"""mrhil plant_sim: fractional-order quarter-car plant, offline solvers, analyses and the HIL rig."""
