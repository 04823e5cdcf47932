"""Simulated stereo rig, checkerboard, printed markers and breathing patient, for tests, benchmarks,
the simulator and the demo.

The real path (:mod:`perception.stereo`, :mod:`perception.tracking`, :mod:`perception.cameras`, ...)
imports nothing from here; ``tests/test_layering.py`` holds that rule.

- :mod:`perception.synthetic.rig`: the truth of a simulated stereo rig from ``[perception.stereo]``.
- :mod:`perception.synthetic.board`: checkerboard views through that rig, for calibration.
- :mod:`perception.synthetic.markers`: printed ArUco markers drawn through a calibrated camera.
- :mod:`perception.synthetic.patient`: skin markers of a breathing, swaying patient seen by the rig.
- :mod:`perception.synthetic.sequence`: recorded sequences of that patient with their truth.
"""
