"""The simulated world: a projector and camera that render what the real ones would see, and what they look at.

- :mod:`rig.sim.devices`, :mod:`rig.sim.render`, :mod:`rig.sim.clock`, :mod:`rig.sim.calibration`: the simulated rig
- :mod:`rig.sim.scenes`, :mod:`rig.sim.target`: scenes (plane, sphere, face, the ChArUco board)
- :mod:`rig.sim.face`: the parametric face and its expressions
- :mod:`rig.sim.subject`: the synthetic subject (expression sequences under head motion, skin markers, scans
  with ground truth)
- :mod:`rig.sim.sequence`: that subject played in time, as a scene of the live rig
"""
