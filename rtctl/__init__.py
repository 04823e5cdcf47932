"""rtctl: real-time control service for the seed implantation robot (UR5e).

Packages of the project:
- rtctl: config, controller simulator, arm adapter, control loop, service, CLI
- safety: safety state machine, command gateway, audit log
- perception: imaging, stereo calibration, marker tracking, registration
- speech: audio input, denoising, endpointing, grammar recognition
"""

__version__ = "0.1.0"
