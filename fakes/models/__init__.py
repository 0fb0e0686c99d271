"""One behaviour model per simulated device, driven by the clock, with no transport in it.

- ``plc.EnclosurePLC``: interlock inputs, outputs cellctl writes, the heartbeat watchdog, laser enable;
- ``scanhead.ScanHead``: tile patterns, arm / fire / stop / reset, raster timing, its fault latch;
- ``source.LaserSourceModel``: emission, set-point, aiming beam, its fault latch;
- the arm is the emulated UR controller's ``fakes.ur_controller.model.Controller`` for the RTDE
  simulator, and ``fakes.robot.FakeRobot``'s own straight-line model in process (see its docstring).

Adapters carry a model over a transport: in process for the fast tests (``fakes.enclosure``,
``fakes.laser``) and over Modbus TCP (``fakes.modbus_sim``) or a serial pty
(``fakes.serial_laser_sim``) for the real drivers. Each model names its fault kinds in a table;
a fault kind the model does not act on itself (a link that goes down, a reply that never comes)
is a transport fault, carried out by each adapter in its own terms.
"""
