"""Bridges from the swarm's (v, ω) commands to real vehicles.

- ``gateways.mavlink``: ArduPilot Rover over MAVLink 2 (pymavlink), with a stand-in rover for tests.
"""
