"""mrhil controller: the real-time variable-feedback semi-active damper controller.

It talks to the world only through ``bridge`` and never imports ``plant_sim``.

Modules (imported explicitly; this package imports nothing heavy on its own):

* ``controller.config``    - ``ControllerConfig`` / ``RtOptions`` (frozen), ``load_config(path)`` (TOML)
* ``controller.law``       - u1 = K1 y, u2 = K2 z -> currents, saturation, rate limit, semi-active clip
* ``controller.estimator`` - z = D^q y + u1 from displacement samples (GL / fractional BDF2, ring
  buffer) and a filtered derivative
* ``controller.safety``    - INIT / ACTIVE / DEGRADED / FAIL_SAFE / LISTEN_ONLY with hysteresis; fault
  bits of the DBC's CTRL_STATUS ``Faults``
* ``controller.core``      - ``Controller(config, contract)``: ``on_sensor(reject, frame, t_rx_ns)``,
  ``on_timeout(t_ns)`` -> ``ControlOutput | None``; pure logic, the same live, offline and in replay
* ``controller.loop``      - ``ControlLoop(config, contract, bus, recorder=None, record_frames=True)``,
  ``.run(stop_event=None, duration_s=None) -> LoopMetrics`` (thread-safe ``stop()``)
* ``controller.replay``    - replay mode 2: ``replay_through_controller(log, changes={...})``
* ``controller.rt``        - SCHED_FIFO, affinity, mlockall, gc freeze, GIL switch interval
"""
