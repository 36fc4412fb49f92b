"""Pipeline files the tests share."""

# tiny captures of a rig calibrated beforehand (the simulator's truth copied to calibration.json)
TINY_CALIBRATED = """
[sfm]
calibration_file = "calibration.json"
[mvs]
width = 0
height = 0
num_planes = 32
subplane = true
[rectify]
width = 0
height = 0
[pack]
test_fraction = {test_fraction}
"""
