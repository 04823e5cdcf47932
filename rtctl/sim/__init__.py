"""UR e-series controller simulator: the real ur-rtde client drives it over loopback.

- :mod:`.rtde_protocol`: RTDE framing and the variable type table (UR's RTDE guide)
- :mod:`.kinematics`: UR5e forward kinematics (public DH parameters) and an IK step
- :mod:`.arm_model`: the simulated arm, a pure function of commands and time
- :mod:`.controller`: program state, the script server and the physics thread around the arm model, faults
- :mod:`.dashboard`: the dashboard server and the `sim ...` test and fault-injection commands
- :mod:`.rtde_server`: RTDE recipes, input packages and output streams, one writer thread per connection
"""
