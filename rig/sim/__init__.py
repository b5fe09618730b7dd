"""The simulated rig: a projector and camera that render what the real ones would see."""
