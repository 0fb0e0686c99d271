"""One behaviour model per simulated device, driven by the clock, with no transport in it.

- ``plc.EnclosurePLC``: interlock inputs, outputs cellctl writes, the heartbeat watchdog, laser enable;
- ``scanhead.ScanHead``: tile patterns, arm / fire / stop / reset, raster timing, its fault latch;
- ``source.LaserSourceModel``: emission, set-point, aiming beam, its fault latch;
- the arm: two models held to one Robot contract and sharing their fault table (``arm``): the
  emulated UR controller (``fakes.ur_controller``) behind RTDE, and ``fakes.robot.FakeRobot``'s
  straight-line model in process, which stays cheap enough for thousand-tile runs.

Adapters carry a model over a transport: in process for the fast tests (``fakes.enclosure``,
``fakes.laser``) and over Modbus TCP (``fakes.modbus_sim``) or a serial pty
(``fakes.serial_laser_sim``) for the real drivers. Each model names its fault kinds in a table;
a fault kind the model does not act on itself (a link that goes down, a reply that never comes)
is a transport fault, carried out by each adapter in its own terms.
"""
