"""The HIL rig (``mrhil hil``): the bench above ``plant_sim`` and ``controller``, composing them.

``plant_sim`` (the plant node) and ``controller`` (the device under test) are peers that never
import each other; only this package puts them on one bus with a recorder.

- :mod:`rig.config`: ``HilConfig``, ``Segment``, ``plan_segments``, ``controller_config_for``;
- :mod:`rig.run`: ``run_hil`` (picks the topology, owns the recorder, the Rerun output, the summary);
- :mod:`rig.embedded`: embedded threads on ``virtual:`` buses, and vehicle mode without a plant;
- :mod:`rig.procs`: the spawned plant/controller processes (real interfaces);
- :mod:`rig.control`: the controller loop as the rig runs it (``ControllerThread``);
- :mod:`rig.sinks`: the recorder stand-ins (``IdleHint``, ``TeeRecorder``, ``QueueRecorder``), each a
  ``bridge.mcap_log.RecordSink``;
- :mod:`rig.metadata`: the run's MCAP metadata (the one place q and the gains are written);
- :mod:`rig.live`: the Rerun output (live view or ``.rrd``);
- :mod:`rig.reference`: the same discrete loop offline, without a bus (lockstep equivalence);
- :mod:`rig.summary`: the run summary computed from the recorded MCAP;
- :mod:`rig.rt_profile`: the controller's real-time profile under ``--rt``;
- :mod:`rig.errors`: ``RigError`` and its Initialization/Operation/Timeout children;
- :mod:`rig.cli.hil`: the ``mrhil hil`` command.

The bus tap that records every frame is ``bridge.tap.BusTap``; the plant-node options shared with
``mrhil plant`` are ``plant_sim.cli.options``. Import the submodules directly; this package imports
nothing heavy.
"""
