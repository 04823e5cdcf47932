"""UR e-series controller simulator: the real ur-rtde client drives it over loopback.

- :mod:`.rtde_protocol`: RTDE framing and the variable type table (UR's RTDE guide)
- :mod:`.kinematics`: UR5e forward kinematics (public DH parameters) and an IK step
- :mod:`.arm_model`: the simulated arm, a pure function of commands and time
- :mod:`.controller`: dashboard / RTDE / script servers around the arm model, faults
"""
