"""Simulated devices behind the driver Protocols, synthetic scenes, and protocol simulators.

Runtime code never imports this package: the registry reaches a fake through ``fake://``.
"""
