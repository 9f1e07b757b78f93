"""Perception: camera frames -> the held rope's particles, its flexibility, and the ring's pose.

The paper's real pipeline with OpenCV in place of SAM. One concept per module, in data-flow order:
``camera`` (calibration file), ``segment`` (rope mask), ``centreline`` (regions, ordered centre
line), ``unproject`` (onto the gripper plane, 1.2 cm resampling), ``aruco_ring`` (ring pose),
``pipeline`` (``perceive`` and ``load_frames``, the entry points), ``render`` (synthetic frames
with ground truth), ``errors``. Nothing is imported here, so importing a submodule stays cheap.
"""
