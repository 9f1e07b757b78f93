"""The Franka bridge: a separate process that plans with Pinocchio and moves the arm.

Data flow: client.py (in the workbench) -> server.py (ZeroMQ, safety) -> planner.py
(primitive -> Cartesian waypoints -> kinematics.py IK -> collision.py checks -> timing.py)
-> backends/ (sim: kinematic playback; franka: franky). frames.py holds the simulator/robot
frames contract, protocol.py the message schema; PROTOCOL.md documents the protocol.

Importing this package imports nothing heavy; import the submodules you need.
"""
