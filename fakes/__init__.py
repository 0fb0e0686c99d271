"""Simulated devices behind the driver Protocols, synthetic scenes, and protocol simulators.

Runtime code never imports this package: the registry reaches a fake through ``fake://``, which
the ``cellctl.drivers`` entry points in pyproject.toml map to the classes here. Each device's
behaviour is one model in ``fakes.models``, carried in process and over its protocol.
"""
