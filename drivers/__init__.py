"""Master-side CANopen device drivers: the only place that knows COB-IDs, object indices and device units.

Everything above this package works in SI units (rad, rad/s, N*m at the joint,
strain) and :func:`time.monotonic` seconds; device units (encoder increments,
per-mille of rated torque, ADC counts) are converted here (:mod:`.units`).

Modules
-------
``objects``        COB-IDs, object indices (``Obj``), default PDO layouts, EMCY meanings.
``cia402_states``  CiA 402 statusword decoding and controlword commands (pure functions).
``units``          ``JointScaling`` / ``GaugeScaling``: SI <-> device units.
``pdo_codec``      ``PdoCodec``: a PDO mapping precompiled to one ``struct.Struct``.
``errors``         ``DeviceError(node_id, message)`` and its kinds (boot-up, identity, SDO, read-back, ...).
``network``        ``open_bus`` (python-can conventions: -i/-c/-b, config file, CAN_* variables),
                   ``open_network`` (a connected ``canopen.Network`` that ignores 29-bit frames).
``sync``           ``SyncProducer``: prebuilt SYNC frames sent by the loop.
``heartbeat``      ``HeartbeatProducer`` (the master's) and ``HeartbeatConsumer`` (supervision of devices).
``producer``       ``CyclicProducer``: the master's SYNC, heartbeat and held RPDOs from a process (or thread) of
                   their own in real-time runs, which a stall of the loop cannot stop.
``emcy``           ``EmcyMonitor``: EMCY records with their meaning.
``device``         ``CanopenDevice``: NMT reset/boot-up, identity, SDO with read-back, PDO set-up (CiA 301).
``cia402``         ``Cia402Drive`` (start-up in cyclic synchronous torque) and ``PowerControl``
                   (the power state machine through the cyclic controlword).
``gauge``          ``StrainGauge``: the strain-gauge node (CiA 401 or CiA 404; INTEGER16/32 or REAL32 value).
``cyclic_io``      ``CyclicIO`` / ``Feedback``: SYNC, TPDOs decoded to SI, RPDOs encoded from SI.
``master``         ``Master`` / ``MasterSetup``: the robot's devices started up and run as one cyclic I/O unit.
``cycle``          the frames of one control cycle from a ``MasterSetup`` (for the bus-load count).

The package imports nothing from ``fivebar_hil``: it takes its own parameter
dataclasses (``JointScaling``, ``GaugeScaling``, ``DriveSetup``, ``GaugeSetup``,
``MasterSetup``), so it drives other CANopen set-ups alone;
``fivebar_hil.devices`` builds them from a robot description.

Typical use::

    bus = open_bus(args.interface, args.channel, args.bitrate)
    network = open_network(bus)
    setup = MasterSetup(drives=(DriveSetup(1, JointScaling(10.0, 16384, 0.5), cycle_period_us=2000), ...),
                        gauge=GaugeSetup(4, GaugeScaling(6.1e-8), cycle_period_us=2000), period_s=0.002)
    master = Master(network, setup)
    try:
        master.startup()                       # DeviceError on any device problem
        master.run_power_sequence()            # all drives OPERATION ENABLED
        while running:
            t = master.io.send_sync()
            fb = master.io.wait_feedback(t + budget)
            cw = master.controlwords(fb)
            master.io.send_commands(torque_nm, cw)
            alerts = master.check()
    finally:
        master.close()
        network.disconnect()

The same code drives real devices on ``can0`` and the plant simulator on
``vcan0`` or python-can ``virtual``.
"""
