"""``plcsafe calibrate``: eye-on-base calibration of a PLC camera with an AprilTag on a robot's flange.

``core`` detects, solves and refines (images in, poses out: no simulator in it); ``poses``
plans the robot's views; ``cellfile`` writes the result into the cell file keeping its
comments; ``sim`` is the rig in simulation; ``cli`` the command. docs/calibration.md.
"""
