"""Online contact estimation: the robot's CAN protocol (``canbus``); stream assembly and the EKF follow.

Everything here is torch-free: a robot runs it in plain CPython with NumPy.
"""
