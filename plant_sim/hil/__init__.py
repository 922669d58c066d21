"""The HIL rig (``mrhil hil``): plant node, controller under test and recorder run together.

- :mod:`plant_sim.hil.rig`: ``HilConfig``, ``run_hil`` (embedded threads on ``virtual:``, separate
  processes on real interfaces, vehicle mode without a plant);
- :mod:`plant_sim.hil.procs`: the spawned plant/controller processes;
- :mod:`plant_sim.hil.reference`: the same discrete loop offline, without a bus (lockstep equivalence);
- :mod:`plant_sim.hil.summary`: the run summary computed from the recorded MCAP;
- :mod:`plant_sim.hil.options`: command-line options shared by ``mrhil plant`` and ``mrhil hil``.

Import the submodules directly; this package imports nothing heavy.
"""
